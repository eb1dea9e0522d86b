"""The object frame: user units and axes <-> the unit sphere the networks work in.

`x_n = (x - center) * 2 / diameter`.  Scaling the camera frame by the same
factor keeps projections unchanged, so a user pose `[R | t]` becomes the
normalised pose `[R | (R·center + t) / s]` with `s = diameter / 2`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .extent import box_corners
from .poses import camera_center, make_pose


@dataclass(frozen=True)
class ObjectFrame:
    center: np.ndarray  # (3,) in user units, object frame
    diameter: float  # user units; the sphere of this diameter about `center` holds the object
    up: np.ndarray  # (3,) unit vector, object frame: which way is "up" for crops
    # (8, 3) corners of the extent box the user gave (user units; `extent.box_corners`
    # order), or None when only the sphere is known
    corners: np.ndarray | None = None

    @staticmethod
    def from_box(center, size, up=None) -> ObjectFrame:
        """Axis-aligned box (centre, size) -> the sphere through its corners."""
        size = np.abs(np.asarray(size, float).reshape(3))
        return ObjectFrame(
            np.asarray(center, float).reshape(3),
            float(np.linalg.norm(size)),
            _unit(up if up is not None else (0.0, 0.0, 1.0)),
            box_corners(center, size),
        )

    @staticmethod
    def from_points(points, up=None) -> ObjectFrame:
        """Point cloud -> centre of its bounding box and twice the largest distance from it;
        the corners are its bounding box's."""
        pts = np.asarray(points, float).reshape(-1, 3)
        center = (pts.min(0) + pts.max(0)) / 2
        diameter = 2.0 * float(np.linalg.norm(pts - center, axis=1).max())
        return ObjectFrame(center, diameter, _unit(up if up is not None else (0.0, 0.0, 1.0)),
                           box_corners(center, pts.max(0) - pts.min(0)))

    @property
    def half(self) -> float:
        return self.diameter / 2.0

    def normalise_points(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, float) - self.center) / self.half

    def denormalise_points(self, points_n: np.ndarray) -> np.ndarray:
        return np.asarray(points_n, float) * self.half + self.center

    def normalise_pose(self, pose: np.ndarray) -> np.ndarray:
        pose = np.asarray(pose, float)
        R, t = pose[:, :3], pose[:, 3]
        return make_pose(R, (R @ self.center + t) / self.half)

    def denormalise_pose(self, pose_n: np.ndarray) -> np.ndarray:
        pose_n = np.asarray(pose_n, float)
        R, t = pose_n[:, :3], pose_n[:, 3]
        return make_pose(R, t * self.half - R @ self.center)


def estimate_up(poses: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """Object-frame up from support cameras: the mean of each camera's up (-y) axis.

    People hold cameras upright, so without a user-given `up` this is the
    direction that should point up in crops.
    """
    ups = [-np.asarray(p, float)[:, :3].T @ np.array([0.0, 1.0, 0.0]) for p in poses]
    return _unit(np.mean(ups, axis=0))


def camera_centers(poses, frame: ObjectFrame | None = None) -> np.ndarray:
    """(N,3) camera centres in the object frame (relative to the frame centre when given)."""
    c = np.stack([camera_center(p) for p in poses])
    return c - frame.center if frame is not None else c


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float).reshape(3)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError("up vector must be finite and non-zero")
    return v / n
