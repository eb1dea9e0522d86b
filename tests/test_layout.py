"""The package layout: the pose library needs neither the HTTP framework nor torch, the
runtime never imports the training side, and the runtime wheel and image carry only
`service`."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_pose_library_imports_neither_fastapi_nor_torch():
    code = ("import service, sys; import service.estimators, service.cascade, service.store, "
            "service.geometry, service.support, service.cascade.onnx_runners; "
            "service.estimators.available(); "
            "bad = [m for m in ('fastapi', 'starlette', 'uvicorn', 'torch') if m in sys.modules]; "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


def test_nothing_in_service_imports_model_export_or_torch():
    files = sorted((ROOT / "service").rglob("*.py"))
    assert len(files) > 40
    bad = {str(f.relative_to(ROOT)): sorted(_imports(f) & {"model_export", "torch", "tests"})
           for f in files}
    assert not {f: m for f, m in bad.items() if m}


def test_fastapi_is_imported_by_the_http_layer_only():
    """`service/api/` is the HTTP layer; the command line starts uvicorn on it."""
    users = sorted(str(f.relative_to(ROOT)) for f in (ROOT / "service").rglob("*.py")
                   if _imports(f) & {"fastapi", "starlette", "uvicorn"})
    others = [u for u in users if not u.startswith("service/api/")]
    assert users and others == ["service/__main__.py"], users


def test_the_runtime_wheel_packages_service_only():
    from setuptools.config.pyprojecttoml import read_configuration

    # the packages setuptools puts in the wheel, as it resolves them from pyproject.toml
    cfg = read_configuration(ROOT / "pyproject.toml")["tool"]["setuptools"]
    packages = cfg["packages"]
    assert "service" in packages and "service.estimators" in packages
    assert not [p for p in packages if not p.startswith("service")], packages
    assert set(cfg["package-data"]) == {"service"}
    # the runtime image copies the same
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    copies = [line.split()[1:-1] for line in dockerfile.splitlines() if line.startswith("COPY")]
    assert sorted(sum(copies, [])) == ["README.md", "pyproject.toml", "service"]
