"""Draw a pose on the query image: the object's 3D box (from its extent) and its axes."""

from __future__ import annotations

import itertools

import cv2
import numpy as np

from .geometry import box_corners, transform_points

_EDGES = [(a, b) for a, b in itertools.combinations(range(8), 2)
          if bin(a ^ b).count("1") == 1]  # box corners differing in one coordinate
_LIMIT = 1 << 20


def _project(K: np.ndarray, pose: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cam = transform_points(pose, pts)
    z = cam[:, 2]
    uv = np.full((len(pts), 2), np.nan)
    front = z > 1e-6
    uv[front] = (cam[front] @ K.T)[:, :2] / z[front, None]
    return uv, front


def _line(img, a, b, colour, thickness) -> None:
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return
    pa = tuple(int(v) for v in np.clip(np.round(a), -_LIMIT, _LIMIT))
    pb = tuple(int(v) for v in np.clip(np.round(b), -_LIMIT, _LIMIT))
    cv2.line(img, pa, pb, colour, thickness, cv2.LINE_AA)


def draw_overlay(image: np.ndarray, K, pose, box_center, box_size, *,
                 axis_length: float | None = None, detection_box=None,
                 box_colour: tuple[int, int, int] = (0, 255, 0), axes: bool = True,
                 thickness: int | None = None) -> np.ndarray:
    """RGB uint8 copy of `image` with the box (green), the axes at the object origin
    (x red, y green, z blue) and, when given, the 2D detection box (yellow)."""
    out = np.ascontiguousarray(image.copy())
    K = np.asarray(K, float)
    thickness = thickness or max(1, int(round(max(out.shape[:2]) / 400)))
    if detection_box is not None and np.all(np.isfinite(detection_box)):
        x0, y0, x1, y1 = np.clip(np.round(np.asarray(detection_box, float)), -_LIMIT, _LIMIT)
        cv2.rectangle(out, (int(x0), int(y0)), (int(x1), int(y1)), (255, 220, 0), thickness)
    if pose is None:
        return out
    pose = np.asarray(pose, float)
    corners = box_corners(box_center, box_size)
    uv, front = _project(K, pose, corners)
    for a, b in _EDGES:
        if front[a] and front[b]:
            _line(out, uv[a], uv[b], box_colour, thickness)
    if not axes:
        return out
    length = axis_length if axis_length is not None else 0.5 * float(
        np.max(np.abs(np.asarray(box_size, float))))
    axes = np.array([[0, 0, 0], [length, 0, 0], [0, length, 0], [0, 0, length]], float)
    uv, front = _project(K, pose, axes)
    for i, colour in ((1, (255, 0, 0)), (2, (0, 255, 0)), (3, (0, 0, 255))):
        if front[0] and front[i]:
            _line(out, uv[0], uv[i], colour, thickness + 1)
    return out


def encode_png(image_rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    if not ok:  # pragma: no cover
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()
