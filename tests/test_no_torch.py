"""`service/` is the runtime: every module must import with torch unavailable."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests.shared_data import LMO, needs_lmo

ROOT = Path(__file__).resolve().parents[1]

_SCRIPT = r"""
import importlib, importlib.abc, pkgutil, sys

class _NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {"torch", "torchvision", "onnxscript"}:
            raise ImportError(f"{name} is blocked: service/ must run without torch")
        return None

sys.meta_path.insert(0, _NoTorch())
import service
names = [m.name for m in pkgutil.walk_packages(service.__path__, "service.")]
for name in names:
    if name.endswith("__main__"):
        continue
    importlib.import_module(name)
assert not any(m.split(".")[0] == "torch" for m in sys.modules)
print(len(names))
"""


def test_service_imports_without_torch():
    out = subprocess.run([sys.executable, "-c", _SCRIPT], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.strip()) >= 5


_RUN_CASCADE = _SCRIPT.split("import service")[0] + r"""
from service.datasets import bop
from service.estimators import EstimatorOptions, build_estimator
from service.support import read_image
task = bop.prepare_task(sys.argv[1], 2, 1, 16, limit=1)
est = build_estimator("learned-cascade", task.support, EstimatorOptions(top_k=2))
q = task.queries[0]
res = est.estimate(read_image(q.image_path), q.K)
assert res.pose is not None and len(res.candidates) == 2
assert not any(m.split(".")[0] == "torch" for m in sys.modules)
print(sorted(res.timing_ms))
"""


@needs_lmo
def test_shipped_cascade_runs_without_torch():
    """The bundled ONNX model serves a real LM-O query with torch blocked."""
    out = subprocess.run([sys.executable, "-c", _RUN_CASCADE, str(LMO)], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "refiner" in out.stdout
