"""Farthest-point sampling of support views (design §2)."""

from __future__ import annotations

import numpy as np


def farthest_point_sampling(
    points: np.ndarray, k: int, *, start: int | None = None, directions: bool = False
) -> np.ndarray:
    """Indices of `k` points in FPS order; every prefix of the order is itself spread.

    `start` defaults to the point farthest from the centroid, which makes the
    order independent of input order up to ties.  With `directions=True`
    points are compared as unit vectors (viewing directions) so distance to
    the object does not dominate.
    """
    pts = np.asarray(points, float).reshape(-1, 3)
    n = len(pts)
    if not 0 < k <= n:
        raise ValueError(f"k must be in 1..{n}, got {k}")
    if directions:
        pts = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    if start is None:
        start = int(np.argmax(np.linalg.norm(pts - pts.mean(0), axis=1)))
    order = [start]
    dist = np.linalg.norm(pts - pts[start], axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(dist))
        order.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(pts - pts[nxt], axis=1))
    return np.asarray(order, dtype=int)
