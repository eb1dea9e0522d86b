"""`service/` is the runtime: every module must import with torch unavailable."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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
