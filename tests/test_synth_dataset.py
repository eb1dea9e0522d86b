"""npz shard cache, worker index split, torch wrapper (stand-in torch), import without torch."""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path

import numpy as np

from model_export.synth.dataset import (
    ShardCache,
    make_torch_dataset,
    read_shard,
    worker_indices,
    write_shard,
)
from model_export.synth.samples import SynthConfig, make_generator, to_arrays

ROOT = Path(__file__).resolve().parents[1]
CFG = SynthConfig(group_size=2, selector_views=6)


def test_worker_indices_partition():
    got = [list(worker_indices(3, 40, w, 3, 4)) for w in range(3)]
    flat = sorted(i for g in got for i in g)
    assert flat == list(range(3, 40))
    assert all((i // 4) % 3 == w for w, g in enumerate(got) for i in g)
    endless = worker_indices(0, None, 1, 2, 5)
    assert [next(endless) for _ in range(7)] == [5, 6, 7, 8, 9, 15, 16]


def test_shard_cache_round_trip(tmp_path):
    cache = ShardCache(tmp_path, "selector", 3, CFG, shard_size=2)
    a = cache[3]
    assert cache.path(1).exists()
    again = ShardCache(tmp_path, "selector", 3, CFG, shard_size=2)[3]  # read back from disk
    direct = make_generator("selector", 3, CFG)(3)
    for x in (again, direct):
        da, dx = to_arrays(a), to_arrays(x)
        assert all(np.array_equal(da[k], dx[k]) for k in da)
    p = write_shard(tmp_path / "x.npz", [a, a])
    assert len(read_shard(p)) == 2


def test_torch_wrapper_with_stand_in(monkeypatch):
    """The IterableDataset logic, run against a minimal stand-in for torch."""
    fake = types.ModuleType("torch")
    data = types.ModuleType("torch.utils.data")
    utils = types.ModuleType("torch.utils")

    class IterableDataset:
        pass

    info = {"value": None}
    data.IterableDataset = IterableDataset
    data.get_worker_info = lambda: info["value"]
    utils.data = data
    fake.utils = utils
    fake.from_numpy = lambda a: ("tensor", a)
    for name, mod in (("torch", fake), ("torch.utils", utils), ("torch.utils.data", data)):
        monkeypatch.setitem(sys.modules, name, mod)
    ds = make_torch_dataset("selector", 3, CFG, start=0, stop=4)
    assert len(ds) == 4
    items = list(ds)
    assert [int(it["index"][1]) for it in items] == [0, 1, 2, 3]
    assert items[0]["query"][0] == "tensor" and isinstance(items[0]["object_id"], str)
    info["value"] = types.SimpleNamespace(id=1, num_workers=2)
    assert [int(it["index"][1]) for it in ds] == [2, 3]  # second worker: second block
    ds.set_epoch(1)
    assert [int(it["index"][1]) for it in ds] == [6, 7]


_SCRIPT = r"""
import importlib, importlib.abc, pkgutil, sys

class _NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "torch":
            raise ImportError("blocked")
        return None

sys.meta_path.insert(0, _NoTorch())
import model_export.synth as synth
for m in pkgutil.walk_packages(synth.__path__, "model_export.synth."):
    importlib.import_module(m.name)
from model_export.synth.dataset import make_torch_dataset
try:
    make_torch_dataset("detector")
except ImportError as e:
    print("ok", "train" in str(e))
"""


def test_synth_imports_without_torch():
    out = subprocess.run([sys.executable, "-c", _SCRIPT], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok True"
