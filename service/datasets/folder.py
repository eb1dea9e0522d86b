"""A posed capture in the support-folder format as an evaluation set (`evaluate folder`).

The folder holds `manifest.json` (`{"id", "units", "extent", "up"?, "views": [{"image", "K",
"pose"}]}`, the upload format) beside its images, and optionally `masks/<stem>.png`.  The
support set is the first `shots` views of a farthest-point order over the camera
directions; the queries are the other views.  As for DTU there is no mesh: the metrics'
model points are the extent box's corners, and a query's detection box is its mask's box
when masks are present, else the box of the projected corners.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry import camera_centers, farthest_point_sampling
from ..support import Manifest, SupportSet, read_image, support_set_from_manifest
from .dtu import DtuView


@dataclass(frozen=True)
class Capture:
    root: Path
    manifest: Manifest
    views: list[DtuView]  # mask_path None: the folder has no mask for that view

    @property
    def frame(self):
        return self.manifest.object_frame()

    @property
    def diameter(self) -> float:
        return self.frame.diameter

    def corners(self) -> np.ndarray:
        return self.frame.corners


def load(root: str | Path) -> Capture:
    root = Path(root)
    manifest = Manifest.model_validate_json((root / "manifest.json").read_text())
    views = []
    for i, (v, pose) in enumerate(zip(manifest.views, manifest.poses(), strict=True)):
        mask = root / "masks" / (Path(v.image).stem + ".png")
        views.append(DtuView(i, root / v.image, mask if mask.is_file() else None,
                             np.asarray(v.K, float), pose))
    return Capture(root, manifest, views)


def split_support_queries(capture: Capture, shots: int, limit: int | None = None
                          ) -> tuple[list[DtuView], list[DtuView]]:
    if not 0 < shots < len(capture.views):
        raise ValueError(f"shots must be in 1..{len(capture.views) - 1}, got {shots}")
    centres = camera_centers([v.pose for v in capture.views], capture.frame)
    order = farthest_point_sampling(centres, shots, directions=True)
    chosen = {int(i) for i in order}
    queries = [v for i, v in enumerate(capture.views) if i not in chosen]
    return [capture.views[i] for i in order], queries[:limit] if limit else queries


def build_support_set(capture: Capture, support: list[DtuView]) -> SupportSet:
    m = capture.manifest
    by_name = {v.image: v for v in m.views}
    manifest = m.model_copy(update={"views": [by_name[s.name] for s in support]})
    s = support_set_from_manifest(manifest, {v.name: read_image(v.image_path) for v in support})
    s.meta.update({"dataset": "folder", "indices": [v.index for v in support]})
    return s
