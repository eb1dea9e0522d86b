"""XFeat keypoints and descriptors on onnxruntime (the graph from `model_export.xfeat_export`).

`XFeat.extract(image)` returns sparse keypoints (pixel coordinates of the given
image), their scores and 64-d unit descriptors, plus the dense descriptor map
at 1/8 resolution for verification.  The sparse step follows XFeat's own
inference: 5x5 non-maximum suppression of the keypoint heat map above a
threshold, score = heat x reliability, the `top_k` best, descriptors sampled
bilinearly from the dense map and renormalised.  Images are resized so that
both sides are multiples of 32 and keypoints are scaled back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from ..cascade.onnx_runners import session_options

MODELS = Path(__file__).resolve().parents[1] / "models"
ONNX_NAME = "xfeat.onnx"
MANIFEST_NAME = "xfeat.json"
STRIDE = 8


@dataclass
class Features:
    keypoints: np.ndarray  # (N, 2) x, y in the input image's pixels
    scores: np.ndarray  # (N,)
    descriptors: np.ndarray  # (N, 64) float32, unit length
    dense: np.ndarray  # (64, h, w) unit descriptors on the stride-8 grid of the resized image
    scale: np.ndarray  # (2,) input pixels per resized pixel (x, y)

    def __len__(self) -> int:
        return len(self.keypoints)

    def sample_dense(self, uv: np.ndarray) -> np.ndarray:
        """(N, 64) unit dense descriptors at input-image pixels `uv` (bilinear); points
        outside the image get zeros."""
        return sample_map(self.dense, uv / self.scale)


def _bilinear(dense: np.ndarray, uv: np.ndarray):
    """Corner values and weights of bilinear sampling of a (C, h, w) stride-8 map at
    resized-image pixels `uv` (XFeat's grid: grid_sample, align_corners=False)."""
    c, h, w = dense.shape
    uv = np.where(np.isfinite(uv), np.clip(uv, -1e6, 1e6), -1e6)  # far off: outside
    x = uv[:, 0] / STRIDE - 0.5 + 0.5 / STRIDE
    y = uv[:, 1] / STRIDE - 0.5 + 0.5 / STRIDE
    inside = (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)
    x0 = np.clip(np.floor(x).astype(int), 0, w - 1)
    y0 = np.clip(np.floor(y).astype(int), 0, h - 1)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax = np.clip(x - x0, 0, 1)[:, None]
    ay = np.clip(y - y0, 0, 1)[:, None]
    flat = dense.reshape(c, -1).T
    corners = (flat[y0 * w + x0], flat[y0 * w + x1], flat[y1 * w + x0], flat[y1 * w + x1])
    return corners, ax, ay, inside


def sample_map(dense: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of a (C, h, w) stride-8 map at resized-image pixels `uv`, renormalised;
    zeros outside."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    if len(uv) == 0:
        return np.zeros((0, dense.shape[0]), np.float32)
    (f00, f01, f10, f11), ax, ay, inside = _bilinear(dense, uv)
    out = (1 - ay) * ((1 - ax) * f00 + ax * f01) + ay * ((1 - ax) * f10 + ax * f11)
    out /= np.linalg.norm(out, axis=1, keepdims=True) + 1e-9
    out[~inside] = 0.0
    return out.astype(np.float32)


def sample_map_grad(dense: np.ndarray, uv: np.ndarray):
    """Bilinear samples (N, C) of the map at `uv` (not renormalised; zeros outside) and their
    derivatives (N, C, 2) with respect to u and v (resized-image pixels), in the map's dtype
    (float32 for XFeat's)."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    (f00, f01, f10, f11), ax, ay, inside = _bilinear(dense, uv)
    ax, ay = ax.astype(dense.dtype), ay.astype(dense.dtype)
    top_d, bottom_d = f01 - f00, f11 - f10  # along u on the top and bottom rows
    top = f00 + ax * top_d
    rows = f10 + ax * bottom_d - top  # along v
    val = top + ay * rows
    grad = np.empty(val.shape + (2,), val.dtype)
    grad[..., 0] = (top_d + ay * (bottom_d - top_d)) / STRIDE
    grad[..., 1] = rows / STRIDE
    val[~inside], grad[~inside] = 0.0, 0.0
    return val, grad


def nms_keypoints(heat: np.ndarray, threshold: float, kernel: int = 5) -> np.ndarray:
    """(N, 2) integer x, y of the local maxima of `heat` (H, W) above `threshold`."""
    local_max = cv2.dilate(heat, np.ones((kernel, kernel), np.uint8))
    ys, xs = np.nonzero((heat == local_max) & (heat > threshold))
    return np.stack([xs, ys], 1)


def subpixel(heat: np.ndarray, kp: np.ndarray) -> np.ndarray:
    """Keypoints moved to the vertex of a parabola through the heat at the peak and its two
    neighbours, per axis (at most half a pixel); peaks on the border stay put on that axis."""
    h, w = heat.shape
    x, y = kp[:, 0].astype(int), kp[:, 1].astype(int)
    out = kp.astype(float)
    for axis, inner in ((0, (x > 0) & (x < w - 1)), (1, (y > 0) & (y < h - 1))):
        xi, yi = x[inner], y[inner]
        dx, dy = (1, 0) if axis == 0 else (0, 1)
        a, c, b = heat[yi - dy, xi - dx], heat[yi, xi], heat[yi + dy, xi + dx]
        den = a - 2 * c + b
        safe = np.where(den < -1e-12, den, -1.0)
        shift = np.where(den < -1e-12, 0.5 * (a - b) / safe, 0.0)
        out[inner, axis] += np.clip(shift, -0.5, 0.5)
    return out


class XFeat:
    """One onnxruntime session of the exported XFeat graph."""

    def __init__(self, models_dir: str | Path = MODELS, *, threads: int | None = None,
                 spinning: bool = False) -> None:
        models_dir = Path(models_dir)
        self.record = json.loads((models_dir / MANIFEST_NAME).read_text())
        so = session_options(threads, spinning, None, "xfeat")
        self.session = ort.InferenceSession(str(models_dir / ONNX_NAME), so,
                                            providers=["CPUExecutionProvider"])

    def dense(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The graph's three maps for one RGB uint8 image, and the input/resized pixel scale."""
        h, w = image.shape[:2]
        h32, w32 = max(32, h // 32 * 32), max(32, w // 32 * 32)
        resized = image if (h32, w32) == (h, w) else cv2.resize(
            image, (w32, h32), interpolation=cv2.INTER_LINEAR)
        x = np.ascontiguousarray(resized.transpose(2, 0, 1)[None], dtype=np.float32)
        desc, heat, rel = self.session.run(None, {"image": x})
        return desc[0], heat[0, 0], rel[0, 0], np.array([w / w32, h / h32])

    def extract(self, image: np.ndarray, top_k: int = 2048, threshold: float = 0.05,
                mask: np.ndarray | None = None) -> Features:
        """Sparse features of an RGB uint8 image; `mask` (H, W) keeps keypoints where > 0."""
        return self.keypoints(self.dense(image), top_k, threshold, mask)

    @staticmethod
    def keypoints(maps: tuple, top_k: int = 2048, threshold: float = 0.05,
                  mask: np.ndarray | None = None) -> Features:
        """Sparse features from `dense(image)`'s maps (see `extract`)."""
        desc, heat, rel, scale = maps
        kp = nms_keypoints(heat, threshold)
        if mask is not None and len(kp):
            inside = mask[np.minimum((kp[:, 1] * scale[1]).astype(int), mask.shape[0] - 1),
                          np.minimum((kp[:, 0] * scale[0]).astype(int), mask.shape[1] - 1)] > 0
            kp = kp[inside]
        rh, rw = rel.shape
        score = heat[kp[:, 1], kp[:, 0]] * rel[np.minimum(kp[:, 1] // STRIDE, rh - 1),
                                               np.minimum(kp[:, 0] // STRIDE, rw - 1)]
        order = np.argsort(-score, kind="stable")[:top_k]
        kp, score = subpixel(heat, kp[order]), score[order]
        d = sample_map(desc, kp)
        return Features(kp * scale, score.astype(np.float32), d, desc, scale)
