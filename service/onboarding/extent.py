"""The object's extent from reconstructed points: the points every camera looks at.

In an object-centric capture the object is what stays in view: a point counts when it lies
in front of and inside the image of at least `share` of the cameras.  The box spans the
2nd to 98th percentile of those points on each axis (outliers of the reconstruction left
out), widened by `pad` of its size on each side.
"""

from __future__ import annotations

import numpy as np

from ..geometry import transform_points

MIN_POINTS = 8


def seen_by_all(points: np.ndarray, poses: list[np.ndarray], Ks: list[np.ndarray],
                sizes: list[tuple[int, int]], share: float = 0.9) -> np.ndarray:
    """(P,) mask of the points inside the image of at least `share` of the cameras."""
    points = np.asarray(points, float).reshape(-1, 3)
    seen = np.zeros(len(points), int)
    for pose, K, (w, h) in zip(poses, Ks, sizes, strict=True):
        cam = transform_points(pose, points)
        z = cam[:, 2]
        front = z > 1e-9
        uv = np.full((len(points), 2), -1.0)
        uv[front] = (cam[front] @ np.asarray(K, float).T)[:, :2] / z[front, None]
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        seen += inside
    return seen >= share * len(poses)


def box_of(points: np.ndarray, pad: float = 0.05) -> tuple[list[float], list[float]]:
    """(centre, size) of the 2nd-98th percentile box of `points`, widened by `pad`."""
    points = np.asarray(points, float).reshape(-1, 3)
    if len(points) < MIN_POINTS:
        raise ValueError(f"{len(points)} points; at least {MIN_POINTS} are needed")
    lo, hi = np.percentile(points, 2, axis=0), np.percentile(points, 98, axis=0)
    size = np.maximum(hi - lo, 1e-9) * (1.0 + 2.0 * pad)
    return ((lo + hi) / 2).tolist(), size.tolist()
