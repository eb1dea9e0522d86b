"""The object frame of a reconstruction: origin where the cameras look, up from the cameras.

Origin: the point nearest every registered camera's optical axis (least squares), which is
the object in an object-centric capture.  z: the cameras' mean up vector (people hold
cameras upright).  x: towards the first registered camera, in the plane normal to z.
Scale: the cameras' median distance from the origin is 1 (units "sfm"), or the user's
known camera-to-camera distance in the user's units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import camera_center, estimate_up, make_pose


@dataclass(frozen=True)
class FrameTransform:
    """x_object = scale * R @ (x_sfm - origin)."""

    origin: np.ndarray  # (3,) SfM frame
    R: np.ndarray  # (3, 3) SfM axes -> object axes
    scale: float  # object units per SfM unit

    def points(self, x_sfm: np.ndarray) -> np.ndarray:
        return self.scale * (np.asarray(x_sfm, float).reshape(-1, 3) - self.origin) @ self.R.T

    def pose(self, pose_sfm: np.ndarray) -> np.ndarray:
        """An SfM frame -> camera pose as an object -> camera pose in object units."""
        Rc, tc = np.asarray(pose_sfm, float)[:, :3], np.asarray(pose_sfm, float)[:, 3]
        return make_pose(Rc @ self.R.T, self.scale * (Rc @ self.origin + tc))


def convergence_point(poses: list[np.ndarray]) -> np.ndarray:
    """The least-squares point nearest every camera's optical axis (SfM frame)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for p in poses:
        d = np.asarray(p, float)[2, :3]  # the optical axis in world coordinates (R^T z)
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ camera_center(p)
    if np.linalg.cond(A) > 1e8:  # parallel axes (forward-facing capture): the centres' mean
        raise ValueError("the cameras' optical axes do not converge")
    return np.linalg.solve(A, b)


def object_frame(poses: list[np.ndarray], distance: tuple[int, int, float] | None = None
                 ) -> FrameTransform:
    """The object frame of registered `poses` (SfM frame -> camera); `distance` = (view a,
    view b, their camera centres' distance in user units) sets a metric scale."""
    origin = convergence_point(poses)
    z = estimate_up(poses)
    centres = np.stack([camera_center(p) for p in poses])
    x = centres[0] - origin
    x -= z * float(x @ z)
    if np.linalg.norm(x) < 1e-9 * max(1.0, float(np.linalg.norm(centres[0] - origin))):
        x = np.asarray(poses[0], float)[0, :3]  # camera straight above: its x axis
        x -= z * float(x @ z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    if distance is None:
        scale = 1.0 / float(np.median(np.linalg.norm(centres - origin, axis=1)))
    else:
        a, b, d = distance
        gap = float(np.linalg.norm(centres[a] - centres[b]))
        if gap < 1e-12:
            raise ValueError("the two scale views' cameras coincide")
        scale = d / gap
    return FrameTransform(origin, R, scale)
