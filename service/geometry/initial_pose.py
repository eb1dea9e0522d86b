"""Initial pose from a detection and a selected support view (design §4)."""

from __future__ import annotations

import numpy as np

from .crops import CROP_SIZE, focal_along_ray, ray_crop
from .poses import make_pose
from .rotations import rot_z


def initial_pose(
    K_query: np.ndarray,
    center_px,
    scale: float,
    support_pose_crop: np.ndarray,
    support_K_crop: np.ndarray,
    angle: float,
    *,
    size: int = CROP_SIZE,
) -> np.ndarray:
    """Normalised object -> query camera pose.

    The selected support crop (pose `support_pose_crop` in its look-at crop
    camera with intrinsics `support_K_crop`) is assumed to look like the query
    crop around the detection turned in-plane by `angle`.  Depth along the ray
    = support distance × (query focal along the ray / support focal) / scale;
    rotation = inverse look-at(ray) · Rz(angle) · support rotation.
    """
    sp = np.asarray(support_pose_crop, float)
    warp = ray_crop(K_query, center_px, scale, size=size)
    depth = (
        float(np.linalg.norm(sp[:, 3]))
        * focal_along_ray(K_query, center_px)
        / (float(support_K_crop[0, 0]) * scale)
    )
    pose_crop = make_pose(rot_z(angle) @ sp[:, :3], np.array([0.0, 0.0, depth]))
    return warp.pose_from_crop(pose_crop)
