"""The object's extent box in images: its corners, and photos greyed outside its projection.

Greying everything outside the projected extent box leaves the object alone in a crop;
the synthetic training data (`model_export.synth.samples`) and the diagnostics use it to
take the photos' surroundings out of what a network reads.
"""

from __future__ import annotations

import cv2
import numpy as np

from .poses import project, transform_points

GREY = 128  # the value surroundings are set to (mid-grey, as the rendered-object diagnosis)


def box_corners(center, size) -> np.ndarray:
    """(8, 3) corners of the axis-aligned box; corner i has sign bits (x, y, z) = (i>>2, i>>1,
    i) & 1, so corners differing in one bit share an edge."""
    c = np.asarray(center, float).reshape(3)
    h = np.abs(np.asarray(size, float).reshape(3)) / 2.0
    signs = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], float) * 2 - 1
    return c + signs * h


def scaled_box(corners: np.ndarray, factor: float) -> np.ndarray:
    """The box's corners moved away from its centre by `factor` (a margin for an uncertain
    pose)."""
    corners = np.asarray(corners, float)
    centre = corners.mean(0)
    return centre + factor * (corners - centre)


def hull_mask(shape: tuple[int, int], K: np.ndarray, pose: np.ndarray,
              points: np.ndarray) -> np.ndarray | None:
    """(H, W) bool: pixels inside the convex hull of the projected points; None when a point
    is not in front of the camera (the hull of a box around the camera is not its image)."""
    cam = transform_points(np.asarray(pose, float), np.asarray(points, float))
    if np.any(cam[:, 2] <= 1e-6):
        return None
    uv = project(K, cam)
    limit = 4.0 * max(shape) + 16.0  # far-off corners: clip before the integer cast
    hull = cv2.convexHull(np.round(np.clip(uv, -limit, limit)).astype(np.int32))
    keep = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(keep, hull, 1)
    return keep > 0


def grey_outside(image: np.ndarray, K: np.ndarray, pose: np.ndarray, points: np.ndarray,
                 value: int = GREY) -> np.ndarray:
    """A copy of `image` with every pixel outside the projected points' convex hull set to
    `value`; unchanged (a copy) when the hull is undefined (`hull_mask`)."""
    keep = hull_mask(image.shape[:2], K, pose, points)
    if keep is None:
        return image.copy()
    out = np.full_like(image, value)
    out[keep] = image[keep]
    return out


def grey_outside_box(image: np.ndarray, box: np.ndarray, value: int = GREY) -> np.ndarray:
    """A copy of `image` with every pixel outside `box` [x0, y0, x1, y1] (pixels) set to
    `value`; all of it when the box is not finite (a projection through the camera plane)."""
    box = np.asarray(box, float)
    out = np.full_like(image, value)
    if not np.all(np.isfinite(box)):
        return out
    x0, y0 = np.maximum(np.floor(box[:2]).astype(int), 0)
    x1, y1 = np.ceil(box[2:]).astype(int)
    out[y0:max(y1, y0), x0:max(x1, x0)] = image[y0:max(y1, y0), x0:max(x1, x0)]
    return out
