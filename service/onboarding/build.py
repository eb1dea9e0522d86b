"""An unposed upload -> the posed manifest a user would have uploaded.

With a `board` in the manifest, each view's pose comes from the ChArUco board in it
(`service.board`), in the board's frame and units, and the extent, unless given, from the
space above the board that hides it in the photos (`above_board`).  Otherwise
`build_posed_manifest` runs structure from motion on the views (`service.sfm`), drops the
views it could not register, sets the object frame (`frame`) and the units ("sfm", or the
manifest's units when `scale` gives a known distance), takes the user's extent or
estimates one (`extent`), and returns the posed manifest with what it did (`BuildResult.info`).
A build that cannot give a usable support set raises `BuildFailed` with the reason.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..support import Extent, Manifest, ViewSpec
from . import extent as extent_mod
from .frame import object_frame

Progress = Callable[[str, float], None]  # (stage, fraction of the build done)
SFM_UNITS = "sfm"


class BuildFailed(Exception):
    """The upload cannot become an object; `reason` is shown to the user."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass
class BuildResult:
    manifest: Manifest  # posed: every kept view has a pose; extent and units set
    info: dict = field(default_factory=dict)  # method, registered views, extent source, ...


def _nothing(stage: str, fraction: float) -> None:
    return None


def upload_problems(manifest: Manifest) -> list[tuple[str, str]]:
    """(field, message) of what stops this server from building an unposed upload, checked
    at upload: structure from motion needs pycolmap and takes at most its all-pairs count of
    views."""
    if manifest.posed or manifest.board is not None:
        return []
    try:
        from ..sfm.mapping import MAX_ALL_PAIRS_VIEWS
    except ImportError:
        return [("manifest.views", "this server cannot estimate poses from plain photos "
                 "(install the 'onboarding' extra, pycolmap): give every view a pose, or a "
                 "board")]
    if len(manifest.views) > MAX_ALL_PAIRS_VIEWS:
        return [("manifest.views", f"{len(manifest.views)} views without poses; structure "
                 f"from motion takes at most {MAX_ALL_PAIRS_VIEWS}")]
    return []


def needed_views(total: int, min_views: int) -> int:
    """The fewest registered views a build keeps: `min_views`, and half of the upload."""
    return max(min_views, math.ceil(total / 2))


def build_posed_manifest(manifest: Manifest, images: dict[str, np.ndarray], *,
                         min_views: int = 4, progress: Progress = _nothing) -> BuildResult:
    """The posed manifest of an unposed upload (`images` keyed by views[].image, RGB)."""
    if manifest.posed:
        raise ValueError("the manifest already has poses")
    if manifest.board is not None:
        return _from_board(manifest, images, min_views, progress)
    return _from_sfm(manifest, images, min_views, progress)


def _from_board(manifest: Manifest, images: dict[str, np.ndarray], min_views: int,
                progress: Progress) -> BuildResult:
    import cv2

    from ..board import board_pose
    from .above_board import carve, extent_above

    t0 = time.perf_counter()
    spec = manifest.board
    progress("board detection", 0.05)
    detector = cv2.aruco.CharucoDetector(spec.cv_board())
    names = [v.image for v in manifest.views]
    found = [board_pose(images[v.image], np.asarray(v.K, float), spec, detector=detector)
             for v in manifest.views]
    reg = [i for i, f in enumerate(found) if f is not None]
    if not reg:
        raise BuildFailed(f"no board found: no view shows the {spec.name()} board (check "
                          "board.squares_x, squares_y and dictionary against the print)")
    need = needed_views(len(names), min_views)
    if len(reg) < need:
        raise BuildFailed(f"too few views registered: the board was found in {len(reg)} of "
                          f"{len(names)} views (at least {need} needed)")
    poses = [found[i].pose for i in reg]
    Ks = [np.asarray(manifest.views[i].K, float) for i in reg]
    extent, estimated = manifest.extent, False
    if extent is None:
        progress("extent above the board", 0.3)
        voxels, voxel = carve([images[names[i]] for i in reg], Ks, poses, spec)
        try:
            center, size = extent_above(voxels, voxel)
        except ValueError as exc:
            raise BuildFailed(f"no extent: {exc}; give manifest.extent") from exc
        extent, estimated = Extent(center=center, size=size), True
    posed = Manifest(
        id=manifest.id, extent=extent, units=manifest.units,
        up=manifest.up if manifest.up is not None else [0.0, 0.0, 1.0],
        views=[ViewSpec(image=names[i], K=K.tolist(), pose=P.tolist())
               for i, K, P in zip(reg, Ks, poses, strict=True)])
    info = {"method": "board", "registered_views": len(reg), "views": len(names),
            "unregistered_views": [n for i, n in enumerate(names) if i not in reg],
            "extent_estimated": estimated,
            "board_corners_median": float(np.median([found[i].corners for i in reg])),
            "board_rms_px_median": round(float(np.median([found[i].rms_px for i in reg])), 3),
            "board_s": round(time.perf_counter() - t0, 2)}
    return BuildResult(posed, info)


def _from_sfm(manifest: Manifest, images: dict[str, np.ndarray], min_views: int,
              progress: Progress) -> BuildResult:
    try:
        from ..sfm import SfmOptions, SfmView, estimate_poses
    except ImportError as exc:
        raise BuildFailed("structure from motion needs pycolmap: install the service with "
                          "the 'onboarding' extra") from exc
    t0 = time.perf_counter()
    progress("structure from motion", 0.05)
    views = [SfmView(images[v.image], np.asarray(v.K, float)) for v in manifest.views]
    result = estimate_poses(views, SfmOptions(refine_focal=manifest.refine_focal),
                            progress=lambda stage, f: progress(
                                f"structure from motion: {stage}", 0.05 + 0.55 * f))
    reg = [i for i, p in enumerate(result.poses) if p is not None]
    need = needed_views(len(views), min_views)
    if len(reg) < need:
        raise BuildFailed(f"too few views registered: {len(reg)} of {len(views)} (at least "
                          f"{need} needed); the photos need more overlap or texture")
    progress("object frame", 0.6)
    names = [v.image for v in manifest.views]
    distance = None
    if manifest.scale is not None:
        lost = [n for n in (manifest.scale.view_a, manifest.scale.view_b)
                if names.index(n) not in reg]
        if lost:
            raise BuildFailed(f"scale: view(s) {lost} were not registered")
        distance = (reg.index(names.index(manifest.scale.view_a)),
                    reg.index(names.index(manifest.scale.view_b)), manifest.scale.distance)
    sfm_poses = [result.poses[i] for i in reg]
    try:
        frame = object_frame(sfm_poses, distance)
    except ValueError as exc:
        raise BuildFailed(f"no object frame: {exc}") from exc
    poses = [frame.pose(p) for p in sfm_poses]
    Ks = [np.asarray(result.K[i], float) for i in reg]
    points = frame.points(result.points)
    extent, estimated = manifest.extent, False
    if extent is None:
        sizes = [(images[names[i]].shape[1], images[names[i]].shape[0]) for i in reg]
        seen = points[extent_mod.seen_by_all(points, poses, Ks, sizes)]
        try:
            center, size = extent_mod.box_of(seen)
        except ValueError as exc:
            raise BuildFailed(f"no extent: {len(seen)} reconstructed points are in view of "
                              f"every camera ({exc}); give manifest.extent") from exc
        extent, estimated = Extent(center=center, size=size), True
    posed = Manifest(
        id=manifest.id, extent=extent,
        units=manifest.units if manifest.scale is not None else SFM_UNITS,
        up=manifest.up if manifest.up is not None else [0.0, 0.0, 1.0],
        views=[ViewSpec(image=names[i], K=K.tolist(), pose=P.tolist())
               for i, K, P in zip(reg, Ks, poses, strict=True)])
    info = {"method": "sfm", "registered_views": len(reg), "views": len(views),
            "unregistered_views": [n for i, n in enumerate(names) if i not in reg],
            "extent_estimated": estimated, "points": int(len(points)),
            "pairs_verified": int(result.pairs_verified),
            "sfm_s": round(time.perf_counter() - t0, 2)}
    return BuildResult(posed, info)
