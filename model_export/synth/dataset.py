"""Feeding training: on-disk npz shard cache and a torch `IterableDataset` wrapper.

torch is imported only inside `make_torch_dataset`, so this module (and the
whole synth package) imports without it.

Determinism: sample `i` depends only on `(module, seed, config, i)`; workers
take disjoint blocks of indices (one block = one object group, so a worker's
object/support cache stays warm), hence every worker has its own stream
seeded from the indices it owns, and the dataset's content does not depend
on the number of workers.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .samples import SAMPLE_TYPES, SynthConfig, from_arrays, make_generator, to_arrays


def config_hash(module: str, seed: int, config: SynthConfig | None) -> str:
    cfg = dataclasses.asdict(config or SynthConfig())
    blob = json.dumps({"module": module, "seed": int(seed), "config": cfg}, sort_keys=True,
                      default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:10]


def worker_indices(start: int, stop: int | None, worker_id: int, num_workers: int,
                   block: int) -> Iterator[int]:
    """Indices in [start, stop) (stop None = endless) whose block `i // block` belongs to this
    worker (`block % num_workers == worker_id`)."""
    block = max(int(block), 1)
    b = start // block
    while stop is None or b * block < stop:
        if b % num_workers == worker_id:
            hi = (b + 1) * block if stop is None else min((b + 1) * block, stop)
            yield from range(max(b * block, start), hi)
        b += 1


def write_shard(path: str | Path, samples: list, compress: bool = False) -> Path:
    """Stack samples of one type field-wise into an npz (atomic write)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dicts = [to_arrays(s) for s in samples]
    arrays = {k: np.stack([d[k] for d in dicts]) for k in dicts[0]}
    arrays["__type__"] = np.asarray(type(samples[0]).__name__)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with tmp.open("wb") as fh:
        (np.savez_compressed if compress else np.savez)(fh, **arrays)
    tmp.replace(path)
    return path


def read_shard(path: str | Path) -> list:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    name = str(arrays.pop("__type__"))
    cls = next(c for c in SAMPLE_TYPES.values() if c.__name__ == name)
    n = len(next(iter(arrays.values())))
    return [from_arrays(cls, {k: v[i] for k, v in arrays.items()}) for i in range(n)]


class ShardCache:
    """Samples `i` of one (module, seed, config) stream, cached as npz shards of `shard_size`.

    A missing shard is generated (all its samples) and written; later reads load it.
    """

    def __init__(self, directory: str | Path, module: str, seed: int = 0,
                 config: SynthConfig | None = None, shard_size: int = 64,
                 compress: bool = False) -> None:
        self.dir = Path(directory)
        self.module, self.seed, self.config = module, int(seed), config
        self.shard_size = int(shard_size)
        self.compress = compress
        self.tag = f"{module}_{config_hash(module, seed, config)}"
        self._gen = None
        self._loaded: tuple[int, list] | None = None

    def path(self, shard: int) -> Path:
        return self.dir / self.tag / f"{shard:07d}.npz"

    def _generator(self):
        if self._gen is None:
            self._gen = make_generator(self.module, self.seed, self.config)
        return self._gen

    def shard(self, k: int) -> list:
        if self._loaded is not None and self._loaded[0] == k:
            return self._loaded[1]
        p = self.path(k)
        if p.exists():
            samples = read_shard(p)
        else:
            gen = self._generator()
            samples = [gen(i) for i in range(k * self.shard_size, (k + 1) * self.shard_size)]
            write_shard(p, samples, self.compress)
        self._loaded = (k, samples)
        return samples

    def __getitem__(self, index: int):
        return self.shard(index // self.shard_size)[index % self.shard_size]


def to_tensors(sample, torch) -> dict:
    """Flat dict of tensors (strings stay str); images stay HWC uint8."""
    out = {}
    for k, v in to_arrays(sample).items():
        if v.dtype.kind in "US":
            out[k] = str(v)
        else:
            out[k] = torch.from_numpy(v if v.flags.c_contiguous else v.copy())
    return out


def make_torch_dataset(module: str, seed: int = 0, config: SynthConfig | None = None, *,
                       start: int = 0, stop: int | None = None, cache_dir: str | Path | None = None,
                       shard_size: int = 64, as_tensors: bool = True):
    """A `torch.utils.data.IterableDataset` generating `module` samples on the fly.

    Use with `DataLoader(ds, batch_size=..., num_workers=n)`; each worker
    generates its own blocks of indices.  `stop=None` streams forever; with
    `cache_dir` samples go through a `ShardCache` (generated once, then read).
    `set_epoch(e)` shifts the index range by `e * (stop - start)` for a fresh
    finite epoch.
    """
    try:
        import torch
        from torch.utils.data import IterableDataset, get_worker_info
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("make_torch_dataset needs torch (pip install '.[train]')") from e
    cfg = config or SynthConfig()

    class SynthIterableDataset(IterableDataset):
        def __init__(self) -> None:
            super().__init__()
            self.module, self.seed, self.config = module, seed, cfg
            self.start, self.stop, self.epoch = start, stop, 0

        def set_epoch(self, epoch: int) -> None:
            self.epoch = int(epoch)

        def __len__(self) -> int:
            if self.stop is None:
                raise TypeError("endless stream has no length")
            return self.stop - self.start

        def __iter__(self):
            info = get_worker_info()
            wid, nw = (0, 1) if info is None else (info.id, info.num_workers)
            span = 0 if self.stop is None else self.stop - self.start
            lo = self.start + self.epoch * span
            hi = None if self.stop is None else lo + span
            if cache_dir is not None:
                src = ShardCache(cache_dir, module, seed, cfg, shard_size)
                block = shard_size
            else:
                src = make_generator(module, seed, cfg)
                block = cfg.group_size
            for i in worker_indices(lo, hi, wid, nw, block):
                s = src[i] if cache_dir is not None else src(i)
                yield to_tensors(s, torch) if as_tensors else s

    return SynthIterableDataset()


def take(iterable, n: int) -> list:
    return list(itertools.islice(iterable, n))
