"""Training batches: synthetic samples -> NumPy arrays in exactly the runtime's layout.

Support crops for the selector and refiner go through the service's own
`support_crops` / `rotated_crops` / `stage_inputs`, so training sees the
crops, rotations and volume grids the service will compute.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from service.cascade.prepare import rotated_crops, support_crops
from service.colour import colour_map, colour_model
from service.geometry import CROP_SIZE

from ..synth import SynthConfig, make_generator
from ..synth.dataset import worker_indices

DETECT_FACTOR = 0.5  # query canvases are resized by this before detection (runtime: max_side)
ROTATIONS = np.radians([-90.0, -45.0, 0.0, 45.0, 90.0])
SELECTOR_VIEWS = 16


@dataclass
class Batch:
    module: str
    arrays: dict


def _resize(img: np.ndarray, factor: float) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    size = (round(w * factor), round(h * factor))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


class ModuleStream:
    """Deterministic stream of training arrays for one module (one per DataLoader worker)."""

    def __init__(self, module: str, seed: int, split: str = "train",
                 selector_views: int = SELECTOR_VIEWS, synth: dict | None = None):
        self.module = module
        self.cfg = synth_config(split, synth)
        self.gen = make_generator(module, seed, self.cfg)
        self.selector_views = selector_views
        self._rot_cache: OrderedDict = OrderedDict()
        self._colour_cache: OrderedDict = OrderedDict()

    def sample(self, index: int) -> dict:
        s = self.gen(index)
        return getattr(self, f"_{self.module}")(s, index)

    def _detector(self, s, index: int) -> dict:
        a = DETECT_FACTOR
        image = _resize(s.image, a)
        return {
            "image": image,
            "colour": colour_map(self._colour_table(index), image)[None],
            "center": ((s.center + 0.5) * a - 0.5).astype(np.float32),
            "log2_scale": np.float32(np.log2(s.scale * a)),
            "supports": s.support.images,
            "group": np.int64(index // self.cfg.group_size),
        }

    def _per_group(self, cache: OrderedDict, index: int, make):
        """`make(support)` of the sample's object group, kept for the last two groups."""
        g = index // self.cfg.group_size
        if g not in cache:
            cache[g] = make(self.gen.group(g).support)
            while len(cache) > 2:
                cache.popitem(last=False)
        return cache[g]

    def _colour_table(self, index: int) -> np.ndarray:
        """The group's colour model from all its support photos, as the runtime builds it."""
        return self._per_group(self._colour_cache, index, lambda sup: colour_model(
            sup.images, sup.K, sup.poses, neutral=True))

    def _rotated_support(self, index: int):
        """Wide crops of the group's support photos, turned by the selector rotations."""
        def make(sup):
            n = self.gen.n_support
            crops = support_crops(sup.images[:n], sup.K[:n], sup.poses[:n], sup.up, CROP_SIZE)
            return rotated_crops(crops, ROTATIONS, CROP_SIZE), crops.view_dirs

        return self._per_group(self._rot_cache, index, make)

    def _selector(self, s, index: int) -> dict:
        """All samples of a group share its first `selector_views` supports (FPS order), as
        the runtime compares the query with every support view; the target is the nearest."""
        rot, dirs = self._rotated_support(index)
        n = min(self.selector_views, len(dirs))
        target_view = int(np.argmax(s.view_cos[:n]))
        diff = np.angle(np.exp(1j * (s.view_angles[target_view] - ROTATIONS)))
        r = int(np.argmin(np.abs(diff)))
        return {
            "query": s.query, "supports": rot[:n], "view_dirs": dirs[:n],
            "group": np.int64(index // self.cfg.group_size),
            "target_view": np.int64(target_view), "target_rot": np.int64(r),
            "target_residual": np.float32(diff[r]),
            "view_cos": s.view_cos[:n].astype(np.float32),
        }

    def _refiner(self, s, index: int) -> dict:
        return {
            "query": s.query, "query_K": s.query_K, "pose_init": s.pose_init,
            "pose_gt": s.pose_gt, "supports": s.support.images, "support_K": s.support.K,
            "support_poses": s.support.poses,
        }


def collate(items: list[dict]) -> dict:
    return {k: np.stack([np.asarray(it[k]) for it in items]) for k in items[0]}


def _is_plain_field(cls, path: str) -> bool:
    """Whether a dotted field path of `cls` ends at a plain (non-config) field, each name
    before it a nested config."""
    from dataclasses import MISSING, fields

    *parents, leaf = path.split(".")
    for name in parents:
        f = {f.name: f for f in fields(cls)}.get(name)
        if f is None or f.default_factory is MISSING:  # nested configs are default factories
            return False
        cls = type(f.default_factory())
    f = {f.name: f for f in fields(cls)}.get(leaf)
    return f is not None and f.default_factory is MISSING


def parse_synth(spec: str | None) -> dict:
    """"mesh_prob=0.6,distractors=4:7,support.resolution=0.4:0.6" -> SynthConfig overrides,
    checked by name: a number, or a range `LO:HI` for a tuple field (integers stay
    integers); a dotted name reaches a nested config (`support.`, `effects.`,
    `support.effects.`).  `synth_config` applies them."""
    if not spec:
        return {}
    out = {}
    for part in spec.split(","):
        key, _, value = part.partition("=")
        if not _is_plain_field(SynthConfig, key) or not value:
            raise ValueError(f"synthetic-data override {part!r}: expected NAME=NUMBER or "
                             f"NAME=LO:HI with NAME a SynthConfig field (dotted for the "
                             f"support and effects configs)")
        nums = [float(v) for v in value.split(":")]
        if len(nums) > 1:
            out[key] = tuple(int(v) if v.is_integer() else v for v in nums)
        else:
            out[key] = nums[0]
    return out


# SynthConfig overrides that change what the networks are given, as the runtime will give
# it (not the scenes drawn): validation applies them too
INPUT_FORMAT = ("refiner_grey_box",)


def input_format(synth: dict) -> dict:
    """The `INPUT_FORMAT` part of a module's overrides (for validation)."""
    return {k: v for k, v in synth.items() if k in INPUT_FORMAT}


def synth_config(split: str = "train", synth: dict | None = None) -> SynthConfig:
    """SynthConfig for `split` with `parse_synth`'s overrides, nested ones included."""
    from dataclasses import replace

    def apply(cfg, over: dict):
        top = {k: v for k, v in over.items() if "." not in k}
        for name in {k.split(".", 1)[0] for k in over if "." in k}:
            inner = {k.split(".", 1)[1]: v for k, v in over.items()
                     if k.startswith(name + ".")}
            top[name] = apply(getattr(cfg, name), inner)
        return replace(cfg, **top)

    return apply(SynthConfig(split=split), synth or {})


def torch_loader(module: str, seed: int, batch: int, workers: int, start: int = 0,
                 split: str = "train", synth: dict | None = None):
    """Endless DataLoader of collated NumPy batches; index blocks follow object groups.
    `synth` overrides SynthConfig fields for this stream (e.g. fewer plain objects)."""
    import torch
    from torch.utils.data import DataLoader, IterableDataset, get_worker_info

    class _DS(IterableDataset):
        def __iter__(self):
            info = get_worker_info()
            wid, nw = (0, 1) if info is None else (info.id, info.num_workers)
            stream = ModuleStream(module, seed, split, synth=synth)
            for i in worker_indices(start, None, wid, nw, stream.cfg.group_size):
                yield stream.sample(i)

    del torch
    return DataLoader(_DS(), batch_size=batch, num_workers=workers, collate_fn=collate,
                      persistent_workers=workers > 0, prefetch_factor=4 if workers else None)
