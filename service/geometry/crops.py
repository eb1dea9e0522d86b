"""Look-at crops: the homography that turns a camera to face the object (design §2).

A crop is a virtual camera with the same centre as the source camera, rotated
so its optical axis passes through the object centre, with a focal length
chosen so the object's diameter spans `fill * size` pixels and the principal
point at (size/2, size/2).  Rotating about the camera centre is exactly a
homography, so images warp without any depth.  One `CropWarp` carries the
homography, the crop's K and the rotation, and maps poses both ways.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .poses import make_pose
from .rotations import rot_z

CROP_SIZE = 128
CROP_FILL = 0.95


@dataclass(frozen=True)
class CropWarp:
    H: np.ndarray  # 3x3, source pixels -> crop pixels
    K: np.ndarray  # 3x3 crop intrinsics
    R_align: np.ndarray  # source camera frame -> crop camera frame
    size: int

    def pose_to_crop(self, pose: np.ndarray) -> np.ndarray:
        """Object -> source-camera pose into object -> crop-camera pose."""
        pose = np.asarray(pose, float)
        return make_pose(self.R_align @ pose[:, :3], self.R_align @ pose[:, 3])

    def pose_from_crop(self, pose_crop: np.ndarray) -> np.ndarray:
        pose_crop = np.asarray(pose_crop, float)
        return make_pose(self.R_align.T @ pose_crop[:, :3], self.R_align.T @ pose_crop[:, 3])

    def to_crop_pixels(self, uv: np.ndarray) -> np.ndarray:
        return _apply_h(self.H, uv)

    def to_source_pixels(self, uv: np.ndarray) -> np.ndarray:
        return _apply_h(np.linalg.inv(self.H), uv)

    def warp(
        self,
        image: np.ndarray,
        interpolation: int = cv2.INTER_LINEAR,
        border_value: float | tuple = 0,
    ) -> np.ndarray:
        return cv2.warpPerspective(
            image,
            self.H,
            (self.size, self.size),
            flags=interpolation,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=border_value,
        )

    def valid(self, source_shape: tuple[int, ...]) -> np.ndarray:
        """(size, size) uint8: 255 where the crop samples the source image, 0 off it, as
        `warp` of an all-255 image gives.  A crop whose corners all map at least one pixel
        inside the image samples it everywhere (the image of the square is convex when no
        corner lies behind the source camera) and needs no warp."""
        n = self.size
        src = np.linalg.solve(self.H, np.array([[0, n - 1, 0, n - 1], [0, 0, n - 1, n - 1],
                                                [1, 1, 1, 1]], float))
        h, w = source_shape[:2]
        if np.all(src[2] > 0):
            x, y = src[0] / src[2], src[1] / src[2]
            if x.min() >= 0 and y.min() >= 0 and x.max() <= w - 2 and y.max() <= h - 2:
                return np.full((n, n), 255, np.uint8)
        return self.warp(np.full((h, w), 255, np.uint8))

    def rotated(self, angle: float) -> CropWarp:
        """The same crop turned in-plane by `angle` (radians; clockwise on screen for > 0)."""
        Rz = rot_z(angle)
        H_rot = self.K @ Rz @ np.linalg.inv(self.K)
        return CropWarp(H_rot @ self.H, self.K, Rz @ self.R_align, self.size)


def crop_disk_mask(warp: CropWarp, source_shape: tuple[int, ...], radius: float) -> np.ndarray:
    """uint8 mask (255 = keep) of the crop pixels within `radius` of its centre that come from
    inside the source image, at least about 2 px from its border (5 x 5 erosion)."""
    valid = cv2.erode(warp.valid(source_shape), np.ones((5, 5), np.uint8))
    mask = np.zeros_like(valid)
    cv2.circle(mask, (warp.size // 2, warp.size // 2), int(radius), 255, -1)
    return mask & valid


def crop_intrinsics(focal: float, size: int = CROP_SIZE) -> np.ndarray:
    return np.array([[focal, 0.0, size / 2.0], [0.0, focal, size / 2.0], [0.0, 0.0, 1.0]])


def look_at_rotation(direction: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """Rotation (source camera -> crop camera) whose z axis is `direction`.

    `up` (source camera frame) is made to point to -y in the crop; when it is
    missing or nearly parallel to the direction, the source camera's own up
    (-y) is used, then its x axis, so the roll stays as close as possible to
    the source's.
    """
    z = np.asarray(direction, float).reshape(3)
    z = z / np.linalg.norm(z)
    candidates = ([] if up is None else [np.asarray(up, float).reshape(3)]) + [
        np.array([0.0, -1.0, 0.0]),
        np.array([1.0, 0.0, 0.0]),
    ]
    for u in candidates:
        u_perp = u - (u @ z) * z
        n = np.linalg.norm(u_perp)
        if n > 1e-3 * max(np.linalg.norm(u), 1e-12):
            y = -u_perp / n
            break
    x = np.cross(y, z)
    return np.stack([x, y, z])


def focal_along_ray(K: np.ndarray, uv) -> float:
    """Pixels per radian (tangentially) at pixel `uv`: f / cos(angle to the optical axis)."""
    K = np.asarray(K, float)
    d = np.linalg.solve(K, np.array([uv[0], uv[1], 1.0]))
    cos = d[2] / np.linalg.norm(d)
    return float(np.sqrt(K[0, 0] * K[1, 1]) / cos)


def object_crop(
    K: np.ndarray,
    pose: np.ndarray,
    *,
    center=(0.0, 0.0, 0.0),
    diameter: float = 2.0,
    up: np.ndarray | None = None,
    size: int = CROP_SIZE,
    fill: float = CROP_FILL,
) -> CropWarp:
    """Crop looking at the object centre of a posed view (support views, training renders).

    `up` is in the object frame; the object sphere of `diameter` spans `fill * size`.
    """
    K = np.asarray(K, float)
    pose = np.asarray(pose, float)
    p = pose[:, :3] @ np.asarray(center, float) + pose[:, 3]
    dist = float(np.linalg.norm(p))
    up_cam = None if up is None else pose[:, :3] @ np.asarray(up, float)
    R_align = look_at_rotation(p, up_cam)
    K_new = crop_intrinsics(fill * size * dist / diameter, size)
    return CropWarp(K_new @ R_align @ np.linalg.inv(K), K_new, R_align, size)


def ray_crop(
    K: np.ndarray, uv, scale: float, *, up_cam: np.ndarray | None = None, size: int = CROP_SIZE
) -> CropWarp:
    """Crop looking along the ray through pixel `uv` (queries around a detection).

    `scale` = object diameter in the source image / (fill * size), measured
    along the ray, so the detected object spans `fill * size` in the crop.
    """
    K = np.asarray(K, float)
    ray = np.linalg.solve(K, np.array([uv[0], uv[1], 1.0]))
    R_align = look_at_rotation(ray, up_cam)
    K_new = crop_intrinsics(focal_along_ray(K, uv) / scale, size)
    return CropWarp(K_new @ R_align @ np.linalg.inv(K), K_new, R_align, size)


def apparent_scale(
    K: np.ndarray,
    pose: np.ndarray,
    *,
    center=(0.0, 0.0, 0.0),
    diameter: float = 2.0,
    size: int = CROP_SIZE,
    fill: float = CROP_FILL,
) -> float:
    """The detector's scale target for a posed object: inverse of `ray_crop`'s scale."""
    pose = np.asarray(pose, float)
    p = pose[:, :3] @ np.asarray(center, float) + pose[:, 3]
    uv = (np.asarray(K, float) @ p)[:2] / p[2]
    return focal_along_ray(K, uv) * diameter / (float(np.linalg.norm(p)) * fill * size)


def _apply_h(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
    uv = np.asarray(uv, float).reshape(-1, 2)
    p = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.asarray(H, float).T
    return p[:, :2] / p[:, 2:3]


def sub_crop(K_old: np.ndarray, angle: float, size: int = CROP_SIZE) -> CropWarp:
    """A crop of a crop: same focal, turned in-plane by `angle`, `size`² about the centre.

    Support views are stored as wide upright crops; turning them to any angle
    this way needs no full image, and a wide enough source leaves no black corners.
    """
    K_old = np.asarray(K_old, float)
    K_new = crop_intrinsics(K_old[0, 0], size)
    Rz = rot_z(angle)
    return CropWarp(K_new @ Rz @ np.linalg.inv(K_old), K_new, Rz, size)


def inplane_angle(R_query: np.ndarray, R_support: np.ndarray) -> float:
    """Angle `a` (radians) with `R_query ≈ rot_z(a) · R_support` (least squares about z).

    Both are object -> crop-camera rotations.  This is the selector's target and
    the refiner's support alignment in the convention of `initial_pose`: the
    query crop looks like the support crop `.rotated(a)`.  Exact when the two
    views share a viewing direction.
    """
    M = np.asarray(R_query, float) @ np.asarray(R_support, float).T
    return float(np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1]))


def sphere_box(K: np.ndarray, pose: np.ndarray, *, center=(0.0, 0.0, 0.0),
               diameter: float = 2.0) -> np.ndarray:
    """[x0, y0, x1, y1]: square box of the object sphere's apparent diameter about its centre.

    This is what a detection (centre + scale) describes, so detections are
    scored against it rather than against a tight mask box.
    """
    pose = np.asarray(pose, float)
    p = pose[:, :3] @ np.asarray(center, float) + pose[:, 3]
    uv = (np.asarray(K, float) @ p)[:2] / p[2]
    half = 0.5 * focal_along_ray(K, uv) * diameter / float(np.linalg.norm(p))
    return np.concatenate([uv - half, uv + half])
