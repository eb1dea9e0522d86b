"""Per-object support preprocessing, done once at upload and kept in memory and on disk.

Each support view is stored as a *wide* upright look-at crop (√2 × the crop
size, same focal) so crops turned to any in-plane angle can be cut from it
later without the full photo.  The features of every view turned by every
selector rotation are computed here once, at all three pyramid levels: the
detector kernels and the selector read the stride-8 maps (the selector its own
when the model has a retrieval path), and the refiner
(with `align="nearest"`) reads the stride-4/2 maps instead of re-running the
feature network on freshly turned crops per query.  When the model exports the frozen
trunk's stride-16 map (t16), it is kept too, for ranking the views (`retrieval.py`).  The
finer maps and t16 are kept in float16 (the pyramid's are 90 % of the bytes; the cast
changes features by < 1e-3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import cached_property
from pathlib import Path

import numpy as np

from ..colour import colour_model
from ..geometry import (
    CROP_FILL,
    ObjectFrame,
    camera_center,
    object_crop,
    sub_crop,
)
from ..geometry.sampling import farthest_point_sampling
from ..support import SupportSet
from .config import CascadeConfig
from .retrieval import unit_channels
from .runners import StageRunners, named_maps

FORMAT_VERSION = 7  # 3: colour_lr; 4: rot_s8; 5: rot_t16; 6: box_n; 7: no greyed maps


@dataclass
class PreparedSupport:
    center: np.ndarray  # object frame (user units)
    diameter: float
    up: np.ndarray
    order: np.ndarray  # (N,) FPS order of views over viewing directions
    wide_crops: np.ndarray  # (N, W, W, 3) uint8 upright crops, focal = crop focal
    wide_K: np.ndarray  # (N, 3, 3)
    crop_K: np.ndarray  # (N, 3, 3) intrinsics of the upright crop_size² crop
    crop_pose: np.ndarray  # (N, 3, 4) normalised object -> upright crop camera
    view_dirs: np.ndarray  # (N, 3) unit camera directions, normalised object frame
    rot_f8: np.ndarray  # (N, R, C, 16, 16) stride-8 features of the rotated crops
    rotations: np.ndarray  # (R,) radians
    rot_f4: np.ndarray  # (N, R, C4, 32, 32) float16, stride-4 maps of the rotated crops
    rot_f2: np.ndarray  # (N, R, C2, 64, 64) float16, stride-2 maps
    colour_lr: np.ndarray  # (16³,) float32 colour model of the object (`service.colour`)
    # (N, R, C, 16, 16) the selector's own maps of the rotated crops (`runners.selector_map`),
    # or empty when the model has no retrieval path and the selector reads rot_f8
    rot_s8: np.ndarray
    # (N, R, 112, 8, 8) float16, the frozen trunk's stride-16 maps of the rotated crops, or
    # empty when the model does not export them (the views are ranked by the selector alone)
    rot_t16: np.ndarray
    box_n: np.ndarray  # (8, 3) the extent box's corners, normalised frame; (0, 3) unknown

    @property
    def selector_f8(self) -> np.ndarray:
        """(N, R, C, 16, 16) the maps the selector compares a query crop with."""
        return self.rot_s8 if self.rot_s8.size else self.rot_f8

    @cached_property
    def unit_t16(self) -> np.ndarray:
        """rot_t16 with every feature vector scaled to unit length (float32), computed once
        per object for the view ranking's cosines; empty when rot_t16 is."""
        return unit_channels(self.rot_t16, 2) if self.rot_t16.size else self.rot_t16

    def rot_maps(self, level: int) -> np.ndarray:
        """The refiner's pyramid level 0/1/2 (stride 8/4/2) of every (view, rotation)."""
        return (self.rot_f8, self.rot_f4, self.rot_f2)[level]

    @property
    def crops(self) -> SupportCrops:
        return SupportCrops(self.wide_crops, self.wide_K, self.crop_K, self.crop_pose,
                            self.view_dirs)

    @property
    def frame(self) -> ObjectFrame:
        corners = self.box_n * (self.diameter / 2) + self.center if len(self.box_n) else None
        return ObjectFrame(self.center, float(self.diameter), self.up, corners)

    def to_arrays(self) -> dict[str, np.ndarray]:
        arrays = {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}
        return {"format_version": np.asarray(FORMAT_VERSION), **arrays}

    @staticmethod
    def from_arrays(z) -> PreparedSupport:
        """From `to_arrays`' mapping (or an open npz); ValueError for another format."""
        if int(z["format_version"]) != FORMAT_VERSION:
            raise ValueError(f"prepared support format {int(z['format_version'])} is not "
                             f"{FORMAT_VERSION}; prepare the object again")
        data = {f.name: np.asarray(z[f.name]) for f in fields(PreparedSupport)}
        data["diameter"] = float(data["diameter"])
        return PreparedSupport(**data)

    def save(self, path: str | Path) -> None:
        np.savez(path, **self.to_arrays())

    @staticmethod
    def load(path: str | Path) -> PreparedSupport:
        with np.load(path) as z:
            return PreparedSupport.from_arrays(z)


def wide_size(crop_size: int) -> int:
    return int(math.ceil(crop_size * math.sqrt(2) / 2)) * 2


@dataclass
class SupportCrops:
    """Look-at crops of posed support views, the geometry part of `PreparedSupport`."""

    wide_crops: np.ndarray  # (N, W, W, 3) uint8
    wide_K: np.ndarray  # (N, 3, 3)
    crop_K: np.ndarray  # (N, 3, 3) upright crop_size² crop
    crop_pose: np.ndarray  # (N, 3, 4) normalised object -> crop camera
    view_dirs: np.ndarray  # (N, 3) float32

    def turned(self, i: int, angle: float, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(image, K, pose) of view i's crop turned in-plane by `angle` (radians)."""
        w = sub_crop(self.wide_K[i], angle, size)
        return w.warp(self.wide_crops[i]), w.K, w.pose_to_crop(self.crop_pose[i])

    def turned_camera(self, i: int, angle: float, size: int) -> tuple[np.ndarray, np.ndarray]:
        """(K, pose) of view i's crop turned by `angle`, without warping the image."""
        w = sub_crop(self.wide_K[i], angle, size)
        return w.K, w.pose_to_crop(self.crop_pose[i])


def support_crops(images, Ks, poses_n, up: np.ndarray, size: int) -> SupportCrops:
    """Wide upright crops of views given by normalised poses (the service and training path)."""
    wide = wide_size(size)
    wide_crops, wide_K, crop_K, crop_pose, dirs = [], [], [], [], []
    for img, K, pose_n in zip(images, Ks, poses_n, strict=True):
        warp = object_crop(K, pose_n, up=up, size=wide, fill=CROP_FILL * size / wide)
        wide_crops.append(warp.warp(img))
        wide_K.append(warp.K)
        crop_K.append(sub_crop(warp.K, 0.0, size).K)
        crop_pose.append(warp.pose_to_crop(pose_n))
        c = camera_center(pose_n)
        dirs.append(c / np.linalg.norm(c))
    return SupportCrops(np.stack(wide_crops), np.stack(wide_K), np.stack(crop_K),
                        np.stack(crop_pose), np.stack(dirs).astype(np.float32))


def rotated_crops(crops: SupportCrops, rotations, size: int) -> np.ndarray:
    """(N, R, size, size, 3) uint8: every view turned by every selector rotation."""
    return np.stack([[crops.turned(i, a, size)[0] for a in rotations]
                     for i in range(len(crops.wide_crops))])


def prepare_support(support: SupportSet, runners: StageRunners,
                    cfg: CascadeConfig | None = None) -> PreparedSupport:
    cfg = cfg or CascadeConfig()
    frame = support.frame
    size = cfg.crop_size
    rotations = np.radians(np.asarray(cfg.rotations_deg, float))
    crops = support_crops([v.image for v in support.views], [v.K for v in support.views],
                          support.normalised_poses(), frame.up, size)
    rot_images = rotated_crops(crops, rotations, size)
    n, r = rot_images.shape[:2]
    maps = batched_features(runners, rot_images.reshape(n * r, size, size, 3))
    box_n = (frame.normalise_points(frame.corners) if frame.corners is not None
             else np.zeros((0, 3)))

    def per_view(name: str) -> np.ndarray:
        m = maps.get(name)
        return m.reshape(n, r, *m.shape[1:]) if m is not None else np.zeros(0, np.float32)

    return PreparedSupport(
        center=frame.center, diameter=frame.diameter, up=frame.up,
        order=farthest_point_sampling(crops.view_dirs, n), wide_crops=crops.wide_crops,
        wide_K=crops.wide_K, crop_K=crops.crop_K, crop_pose=crops.crop_pose,
        view_dirs=crops.view_dirs, rot_f8=per_view("f8"), rotations=rotations,
        rot_f4=per_view("f4"), rot_f2=per_view("f2"),
        colour_lr=colour_model([v.image for v in support.views], [v.K for v in support.views],
                               support.normalised_poses(), neutral=True),
        rot_s8=per_view("s8"), rot_t16=per_view("t16"), box_n=box_n,
    )


def to_chw(images: np.ndarray) -> np.ndarray:
    """(B,H,W,3) uint8 RGB -> (B,3,H,W) float32 0..255 (normalisation is inside the network)."""
    return np.ascontiguousarray(np.asarray(images, np.float32).transpose(0, 3, 1, 2))


# kept per object in float32 (the detector kernels and the selector's input) or float16
_FEATURE_DTYPES = {"f8": np.float32, "s8": np.float32, "f4": np.float16, "f2": np.float16,
                   "t16": np.float16}


def batched_features(runners: StageRunners, images: np.ndarray, batch: int = 32
                     ) -> dict[str, np.ndarray]:
    """The feature stage's maps of many crops by name (`runners.feature_output_names`),
    `batch` crops at a time, each in its kept dtype."""
    outs = [named_maps(runners.feature_outputs, runners.features(to_chw(images[i:i + batch])))
            for i in range(0, len(images), batch)]
    return {k: np.concatenate([o[k] for o in outs]).astype(_FEATURE_DTYPES[k]) for k in outs[0]}
