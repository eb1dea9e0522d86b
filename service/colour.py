"""The object's colour model: which colours are more likely on the object than around it.

From posed support photos, RGB colours (16 levels per channel) are counted inside the
inner half of the projected object sphere and outside 1.1 of its radius; the clipped
log-likelihood ratio, scaled to [-1, 1], is looked up per pixel of a query.  The support
photos usually show the object's surroundings too, so the ratio also learns which
colours of the scene are *not* the object.  `nearest-view` scores detections with it,
and the learned detector takes the back-projected map (`neutral` prior) as an extra
input channel.
"""

from __future__ import annotations

import cv2
import numpy as np

from .geometry import project_points

LEVELS = 16  # quantisation levels per RGB channel
CLIP = 3.0  # |log-likelihood ratio| cap before scaling to [-1, 1]


def quantise(image: np.ndarray) -> np.ndarray:
    """(H,W,3) uint8 RGB -> (H,W) colour index in [0, LEVELS³)."""
    q = (np.asarray(image, np.int32) * LEVELS) // 256
    return (q[..., 0] * LEVELS + q[..., 1]) * LEVELS + q[..., 2]


def colour_model(images, Ks, poses_n, *, neutral: bool = False) -> np.ndarray:
    """(LEVELS³,) float32 ratio table from support photos and their normalised poses
    (object sphere of radius 1 at the origin); images are counted at half resolution.
    Counts start at one each, so a colour never seen scores log(background pixels /
    object pixels); with `neutral` the prior is spread in proportion to each side's total
    instead, so an unseen colour scores 0 however tightly the photos frame the object."""
    n = LEVELS ** 3
    fg, bg = np.zeros(n), np.zeros(n)
    for image, K, pose_n in zip(images, Ks, poses_n, strict=True):
        img = np.asarray(image)[::2, ::2]
        K = np.asarray(K, float)
        pose_n = np.asarray(pose_n, float)
        uv = project_points(K, pose_n, np.zeros((1, 3)))[0] / 2.0
        d = float(np.linalg.norm(pose_n[:, 3]))
        r = float(np.sqrt(K[0, 0] * K[1, 1])) / max(d, 1.0 + 1e-6) / 2.0  # sphere radius
        yy, xx = np.indices(img.shape[:2])
        dist = np.hypot(xx - uv[0], yy - uv[1])
        q = quantise(img)
        fg += np.bincount(q[dist < 0.5 * r], minlength=n)
        bg += np.bincount(q[dist > 1.1 * r], minlength=n)
    if neutral:
        fg, bg = fg + max(fg.sum(), 1.0) / n, bg + max(bg.sum(), 1.0) / n
    else:
        fg, bg = fg + 1.0, bg + 1.0
    lr = np.log(fg / fg.sum()) - np.log(bg / bg.sum())
    return (np.clip(lr, -CLIP, CLIP) / CLIP).astype(np.float32)


def backproject(table: np.ndarray, image: np.ndarray) -> np.ndarray:
    """(H,W) float32 map of the table's value at every pixel of an RGB image."""
    return table[quantise(image)]


def colour_map(table: np.ndarray, image: np.ndarray, stride: int = 8) -> np.ndarray:
    """(H/stride, W/stride) float32: the back-projection averaged over each stride cell,
    the detector's colour input (image sides are multiples of `stride`)."""
    h, w = image.shape[:2]
    return cv2.resize(backproject(table, image), (w // stride, h // stride),
                      interpolation=cv2.INTER_AREA)
