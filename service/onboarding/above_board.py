"""The extent of an object standing on a board: the space above it that hides the board.

Each photo is rectified onto the board's plane with its board pose (a homography) and
compared with the board's own pattern (normalised cross-correlation in a small window),
at the pattern's edges only (uniform squares say nothing).  Where the rectified photo
matches the pattern, the camera sees the board there, so the ray between that board point
and the camera is empty.  A voxel above the board is kept when the rays through it from at
least `min_views` cameras end on pattern edges and none of those shows the board (space
carving against the board); the object's box is the kept voxels' bounding box, down to
the board (z = 0).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from ..board.spec import BoardSpec, render_board
from ..geometry import camera_center

PX_PER_SQUARE = 24  # resolution of the rectified board images
WINDOW = 11  # px: the correlation window
MATCH = 0.5  # NCC above which the board counts as seen
SEEN_SHARE = 0.34  # a voxel is kept when at most this share of its informative rays see the board
EDGE_STD = 60.0  # the pattern's std in the window above which it has edges (0-255 scale)


class BoardPlane:
    """The board's plane as an image: pixel (u, v) <-> board point (x, y, 0)."""

    def __init__(self, spec: BoardSpec) -> None:
        self.spec = spec
        self.s = PX_PER_SQUARE / spec.square  # px per unit
        margin = PX_PER_SQUARE
        self.pattern = render_board(spec, PX_PER_SQUARE, margin).astype(np.float32)
        self.shape = self.pattern.shape
        w, h = spec.size
        self.x0, self.y0 = -(w / 2 + spec.square), h / 2 + spec.square
        mean = cv2.blur(self.pattern, (WINDOW, WINDOW))
        self._pc = self.pattern - mean
        self._pvar = cv2.blur(self._pc ** 2, (WINDOW, WINDOW))
        self.edges = np.sqrt(self._pvar) > EDGE_STD

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        return np.stack([(xy[..., 0] - self.x0) * self.s, (self.y0 - xy[..., 1]) * self.s], -1)

    def seen(self, image: np.ndarray, K: np.ndarray, pose: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """(informative, matching) masks of the plane for one photo: pixels on the pattern's
        edges inside the photo, and those of them where the photo shows the pattern."""
        # plane pixel -> board point -> image pixel
        B = np.array([[1 / self.s, 0, self.x0], [0, -1 / self.s, self.y0], [0, 0, 1]])
        H = np.asarray(K, float) @ np.asarray(pose, float)[:, [0, 1, 3]] @ B
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
        h, w = self.shape
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        rect = cv2.warpPerspective(grey, H, (w, h), flags=flags)
        inside = cv2.warpPerspective(np.ones_like(grey), H, (w, h), flags=flags,
                                     borderValue=0) > 0.99
        inside = cv2.erode(inside.astype(np.uint8), np.ones((WINDOW, WINDOW), np.uint8)) > 0
        mean = cv2.blur(rect, (WINDOW, WINDOW))
        rc = rect - mean
        cov = cv2.blur(rc * self._pc, (WINDOW, WINDOW))
        var = cv2.blur(rc ** 2, (WINDOW, WINDOW))
        ncc = cov / np.sqrt(var * self._pvar + 1e-6)
        informative = inside & self.edges
        return informative, informative & (ncc > MATCH)


def carve(images: list[np.ndarray], Ks: list[np.ndarray], poses: list[np.ndarray],
          spec: BoardSpec, *, voxel: float | None = None, min_views: int = 4
          ) -> tuple[np.ndarray, float]:
    """(N, 3) centres of the voxels above the board that hide it (board frame), and the
    voxel size (default: a sixth of a square)."""
    plane = BoardPlane(spec)
    voxel = voxel or spec.square / 6
    w, h = spec.size
    height = 0.5 * float(np.hypot(w, h))
    xs = np.arange(-w / 2 + voxel / 2, w / 2, voxel)
    ys = np.arange(-h / 2 + voxel / 2, h / 2, voxel)
    zs = np.arange(voxel / 2, height, voxel)
    X = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3)
    informative = np.zeros(len(X), int)
    seen = np.zeros(len(X), int)
    hh, ww = plane.shape
    for image, K, pose in zip(images, Ks, poses, strict=True):
        inf_map, seen_map = plane.seen(image, K, pose)
        C = camera_center(pose)
        below = X[:, 2] < C[2] - 1e-9
        lam = C[2] / (C[2] - X[:, 2])  # the ray from C through X meets z = 0 at lam
        hit = C + lam[:, None] * (X - C)
        uv = np.round(plane.to_pixels(hit[:, :2])).astype(int)
        ok = below & (uv[:, 0] >= 0) & (uv[:, 0] < ww) & (uv[:, 1] >= 0) & (uv[:, 1] < hh)
        u, v = uv[ok, 0], uv[ok, 1]
        informative[ok] += inf_map[v, u]
        seen[ok] += seen_map[v, u]
    keep = (informative >= min_views) & (seen <= SEEN_SHARE * informative)
    grid = keep.reshape(len(xs), len(ys), len(zs))
    labels, n = ndimage.label(grid)
    if n > 1:  # the object is the largest connected part
        sizes = ndimage.sum(grid, labels, index=np.arange(1, n + 1))
        grid = labels == 1 + int(np.argmax(sizes))
    return X[grid.reshape(-1)], voxel


def extent_above(points: np.ndarray, voxel: float) -> tuple[list[float], list[float]]:
    """(centre, size) of the box around the kept voxels, down to the board (z = 0)."""
    pts = np.asarray(points, float).reshape(-1, 3)
    if len(pts) == 0:
        raise ValueError("nothing above the board hides it")
    lo, hi = pts.min(0) - voxel / 2, pts.max(0) + voxel / 2
    lo[2] = 0.0
    return ((lo + hi) / 2).tolist(), (hi - lo).tolist()
