"""Pose-error metrics, equivalent to the BOP toolkit's `pose_error.py` (design §7).

Poses are object -> camera (`x_cam = R·x_obj + t`, OpenCV axes).  Errors are in the
units of the model points and translations (mm for BOP), rotations in degrees,
projection errors in pixels.  Boxes are `[x0, y0, x1, y1]`.

The `*_pose` helpers take 3x4 poses and map a missing estimate (`None`) to `inf`,
so that failures can go straight into medians and success rates.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from .geometry import make_pose, project_points, rotation_angle, transform_points

ADD_THRESHOLD = 0.1  # fraction of the object diameter (ADD(-S)-0.1d)
PRJ_THRESHOLD = 5.0  # pixels (Prj-5)


def _pose(R, t) -> np.ndarray:
    return make_pose(np.asarray(R, float).reshape(3, 3), np.asarray(t, float).reshape(3))


def add(R_est, t_est, R_gt, t_gt, pts) -> float:
    """Average Distance of model points (Hinterstoisser et al. 2012)."""
    p_est = transform_points(_pose(R_est, t_est), pts)
    p_gt = transform_points(_pose(R_gt, t_gt), pts)
    return float(np.linalg.norm(p_est - p_gt, axis=1).mean())


def adi(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD-S / ADI: mean distance from each gt-posed point to the nearest estimate-posed point."""
    p_est = transform_points(_pose(R_est, t_est), pts)
    p_gt = transform_points(_pose(R_gt, t_gt), pts)
    dist, _ = cKDTree(p_est).query(p_gt, k=1)
    return float(np.mean(dist))


add_s = adi


def proj(R_est, t_est, R_gt, t_gt, K, pts) -> float:
    """Mean 2D distance (px) between the model projected under the two poses."""
    uv_est = project_points(K, _pose(R_est, t_est), pts)
    uv_gt = project_points(K, _pose(R_gt, t_gt), pts)
    return float(np.linalg.norm(uv_est - uv_gt, axis=1).mean())


def re(R_est, R_gt) -> float:
    """Rotation error in degrees (geodesic angle of R_est · R_gtᵀ)."""
    return math.degrees(rotation_angle(np.asarray(R_est, float), np.asarray(R_gt, float)))


def te(t_est, t_gt) -> float:
    """Translation error (Euclidean, same units as t)."""
    return float(np.linalg.norm(np.asarray(t_est, float).reshape(3)
                                - np.asarray(t_gt, float).reshape(3)))


def iou(box_a, box_b) -> float:
    """Intersection over union of two `[x0, y0, x1, y1]` boxes (0 when either is empty)."""
    a = np.asarray(box_a, float).reshape(4)
    b = np.asarray(box_b, float).reshape(4)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return 0.0
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(iw, 0.0) * max(ih, 0.0)
    area_a = max(a[2] - a[0], 0.0) * max(a[3] - a[1], 0.0)
    area_b = max(b[2] - b[0], 0.0) * max(b[3] - b[1], 0.0)
    union = area_a + area_b - inter
    return float(inter / union) if union > 0 else 0.0


def projected_box(K, pose, pts) -> np.ndarray | None:
    """Box `[x0, y0, x1, y1]` of the model projected under `pose`; None if a point is behind the
    camera (the projection is then not a bounded region)."""
    if pose is None:
        return None
    cam = transform_points(pose, pts)
    if np.any(cam[:, 2] <= 1e-9):
        return None
    uv = project_points(K, pose, pts)
    return np.concatenate([uv.min(0), uv.max(0)])


def is_symmetric(models_info_entry: dict) -> bool:
    """True when a `models_info.json` entry lists discrete or continuous symmetries."""
    return bool(models_info_entry.get("symmetries_discrete")
                or models_info_entry.get("symmetries_continuous"))


def add_s_01d(R_est, t_est, R_gt, t_gt, pts, diameter: float, symmetric: bool,
              threshold: float = ADD_THRESHOLD) -> bool:
    """ADD(-S)-0.1d success: ADD-S for symmetric objects, ADD otherwise, below 0.1·diameter."""
    err = (adi if symmetric else add)(R_est, t_est, R_gt, t_gt, pts)
    return bool(err < threshold * diameter)


def prj5(R_est, t_est, R_gt, t_gt, K, pts, threshold: float = PRJ_THRESHOLD) -> bool:
    """Prj-5 success: mean projection error below 5 px."""
    return bool(proj(R_est, t_est, R_gt, t_gt, K, pts) < threshold)


# -- pose-level helpers (3x4 poses, None = no estimate -> inf) ------------------------------


def _split(pose) -> tuple[np.ndarray, np.ndarray]:
    pose = np.asarray(pose, float)
    return pose[:, :3], pose[:, 3]


def add_pose(pose_est, pose_gt, pts, symmetric: bool = False) -> float:
    """ADD (or ADD-S when `symmetric`) between 3x4 poses; inf when `pose_est` is None."""
    if pose_est is None:
        return math.inf
    return (adi if symmetric else add)(*_split(pose_est), *_split(pose_gt), pts)


def proj_pose(pose_est, pose_gt, K, pts) -> float:
    if pose_est is None:
        return math.inf
    return proj(*_split(pose_est), *_split(pose_gt), K, pts)


def re_pose(pose_est, pose_gt) -> float:
    if pose_est is None:
        return math.inf
    return re(np.asarray(pose_est, float)[:, :3], np.asarray(pose_gt, float)[:, :3])


def te_pose(pose_est, pose_gt) -> float:
    if pose_est is None:
        return math.inf
    return te(np.asarray(pose_est, float)[:, 3], np.asarray(pose_gt, float)[:, 3])


def pose_errors(pose_est, pose_gt, K, pts, diameter: float, symmetric: bool = False) -> dict:
    """All pose errors of one estimate: add (ADD-S when symmetric), proj, re, te and the two
    success flags.  Errors are inf (flags False) when `pose_est` is None or not finite."""
    if pose_est is not None and not np.all(np.isfinite(np.asarray(pose_est, float))):
        pose_est = None
    e_add = add_pose(pose_est, pose_gt, pts, symmetric)
    e_proj = proj_pose(pose_est, pose_gt, K, pts)
    return {
        "add": e_add,
        "proj": e_proj,
        "rot_err_deg": re_pose(pose_est, pose_gt),
        "trans_err": te_pose(pose_est, pose_gt),
        "add01": bool(e_add < ADD_THRESHOLD * diameter),
        "prj5": bool(e_proj < PRJ_THRESHOLD),
    }
