"""DTU MVS reader (`../shared/data/dtu_scan24`, IDR/NeuS preprocessing).

The scene is fixed, so the world frame is the "object" frame and each view's
world -> camera `Rt` is its object pose (mm).  `scale_mat_0` maps the unit sphere
onto the object region: centre `scale_mat_0[:3, 3]`, radius `scale_mat_0[0, 0]`.

Extent given to the service: the axis-aligned box centred on the sphere whose
circumscribed sphere is that sphere (size `2r/sqrt(3)` per axis), so the service's
diameter equals the sphere's.  There is no mesh: metrics use the box's 8 corners
as model points.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..geometry import ObjectFrame, box_corners, camera_centers, farthest_point_sampling
from ..support import Extent, Manifest, SupportSet, ViewSpec, read_image, support_set_from_manifest


@dataclass(frozen=True)
class DtuView:
    index: int
    image_path: Path
    mask_path: Path
    K: np.ndarray  # 3x3 for the stored images
    pose: np.ndarray  # 3x4 world (object) -> camera, mm

    @property
    def name(self) -> str:
        return self.image_path.name

    def read_image(self) -> np.ndarray:
        return read_image(self.image_path)

    def read_mask(self) -> np.ndarray:
        """HxW bool, True on the object (threshold 127.5)."""
        m = cv2.imread(str(self.mask_path), cv2.IMREAD_UNCHANGED)
        if m is None:
            raise FileNotFoundError(self.mask_path)
        if m.ndim == 3:
            m = m.max(axis=2)
        return m > 127.5

    def mask_box(self) -> np.ndarray:
        """[x0, y0, x1, y1] of the mask's pixel centres (NaNs for an empty mask)."""
        ys, xs = np.nonzero(self.read_mask())
        if len(xs) == 0:
            return np.full(4, np.nan)
        return np.array([xs.min(), ys.min(), xs.max(), ys.max()], float)


@dataclass(frozen=True)
class DtuScene:
    root: Path
    views: list[DtuView]
    center: np.ndarray  # (3,) sphere centre, world mm
    radius: float  # sphere radius, mm

    @property
    def box_size(self) -> np.ndarray:
        return np.full(3, 2.0 * self.radius / np.sqrt(3.0))

    @property
    def diameter(self) -> float:
        return 2.0 * self.radius

    def corners(self) -> np.ndarray:
        """(8, 3) corners of the extent box (the "model points" for metrics)."""
        return box_corners(self.center, self.box_size)


def load_scene(root: str | Path) -> DtuScene:
    root = Path(root)
    cams = json.loads((root / "cameras.json").read_text())
    S = np.asarray(cams["scale_mat_0"], float)
    views = [DtuView(int(f["index"]), root / f["image"], root / f["mask"],
                     np.asarray(f["K"], float), np.asarray(f["Rt"], float))
             for f in cams["frames"]]
    views.sort(key=lambda v: v.index)
    return DtuScene(root, views, S[:3, 3].copy(), float(S[0, 0]))


load = load_scene  # the scene readers' common name (`evaluate._evaluate_scene`)


def split_support_queries(scene: DtuScene, shots: int, limit: int | None = None
                          ) -> tuple[list[DtuView], list[DtuView]]:
    """Support = first `shots` of the FPS order over camera centres (relative to the sphere
    centre); queries = the other views in index order (the first `limit` when given)."""
    if not 0 < shots < len(scene.views):
        raise ValueError(f"shots must be in 1..{len(scene.views) - 1}, got {shots}")
    frame = ObjectFrame.from_box(scene.center, scene.box_size)
    order = farthest_point_sampling(camera_centers([v.pose for v in scene.views], frame), shots)
    support = [scene.views[i] for i in order]
    chosen = {int(i) for i in order}
    queries = [v for i, v in enumerate(scene.views) if i not in chosen]
    if limit is not None:
        queries = queries[:limit]
    return support, queries


def support_manifest(scene: DtuScene, support: list[DtuView], object_id: str = "dtu_scan24",
                     up=None) -> Manifest:
    return Manifest(
        id=object_id, units="mm", up=None if up is None else list(map(float, up)),
        extent=Extent(center=scene.center.tolist(), size=scene.box_size.tolist()),
        views=[ViewSpec(image=v.name, K=v.K.tolist(), pose=v.pose.tolist()) for v in support])


def build_support_set(scene: DtuScene, support: list[DtuView], object_id: str = "dtu_scan24",
                      up=None) -> SupportSet:
    manifest = support_manifest(scene, support, object_id, up)
    s = support_set_from_manifest(manifest, {v.name: v.read_image() for v in support})
    s.meta.update({"dataset": "dtu", "indices": [v.index for v in support]})
    return s
