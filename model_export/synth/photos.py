"""Real photos (BSDS500 under shared/assets/backgrounds) for backgrounds and texture patches."""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from .loaders import read_image_rgb

SHARED = Path(os.environ.get("CAS6D_SHARED",
                           Path(__file__).resolve().parents[3] / "shared"))
ASSETS = SHARED / "assets"
BACKGROUND_DIR = ASSETS / "backgrounds"


class PhotoBank:
    """A list of photo files with a small decoded-image LRU cache (per process)."""

    def __init__(self, files: list[Path], cache_size: int = 96) -> None:
        self.files = sorted(Path(f) for f in files)
        if not self.files:
            raise FileNotFoundError("no photos given")
        self._cache: OrderedDict[Path, np.ndarray] = OrderedDict()
        self.cache_size = cache_size

    @staticmethod
    def from_prefixes(prefixes: list[str], folder: Path = BACKGROUND_DIR) -> PhotoBank:
        files = [f for f in Path(folder).glob("*.jpg") if any(f.name.startswith(p)
                                                             for p in prefixes)]
        return PhotoBank(files)

    def __len__(self) -> int:
        return len(self.files)

    def get(self, i: int) -> np.ndarray:
        f = self.files[i % len(self.files)]
        img = self._cache.get(f)
        if img is None:
            img = read_image_rgb(f)
            self._cache[f] = img
            if len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(f)
        return img

    def random(self, rng: np.random.Generator) -> np.ndarray:
        return self.get(int(rng.integers(len(self.files))))

    def canvas_transform(self, rng: np.random.Generator, size: tuple[int, int],
                         img_shape) -> np.ndarray:
        """3x3 affine (photo px -> canvas px): random crop (30–100 % of the short side, at most
        2.5x upsampled), random flip."""
        W, H = size
        h, w = img_shape[:2]
        lo = float(np.clip(max(W, H) / (2.5 * min(h, w)), 0.3, 1.0))  # <= 2.5x upsampling
        side = min(h, w) * rng.uniform(lo, 1.0)
        cw, ch = (side, side * H / W) if W >= H else (side * W / H, side)
        cw, ch = min(cw, w - 1), min(ch, h - 1)
        x0 = rng.uniform(0, w - cw)
        y0 = rng.uniform(0, h - ch)
        sx, sy = W / cw, H / ch
        A = np.array([[sx, 0, -x0 * sx], [0, sy, -y0 * sy], [0, 0, 1.0]])
        if rng.random() < 0.5:
            A = np.array([[-1.0, 0, W - 1], [0, 1, 0], [0, 0, 1]]) @ A
        return A

    def background(self, rng: np.random.Generator, size: tuple[int, int],
                   H_extra: np.ndarray | None = None, out_size: tuple[int, int] | None = None,
                   photo: int | None = None) -> np.ndarray:
        """Random crop of a random photo (or of photo index `photo`) as a `size` canvas,
        optionally seen through homography `H_extra` (canvas px -> output px, e.g. a
        `CropWarp.H`); uint8 RGB."""
        img = self.random(rng) if photo is None else self.get(photo)
        A = self.canvas_transform(rng, size, img.shape)
        if H_extra is not None:
            A = np.asarray(H_extra, float) @ A
        out_size = out_size or size
        return cv2.warpPerspective(img, A, tuple(int(s) for s in out_size),
                                   flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)

    def patch(self, rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
        """Random photo crop resized to `size` (w, h), uint8 (for textures)."""
        img = self.random(rng)
        h, w = img.shape[:2]
        cw = int(rng.uniform(0.2, 0.8) * w)
        ch = int(np.clip(cw * size[1] / size[0], 8, h - 1))
        x0, y0 = int(rng.integers(0, w - cw)), int(rng.integers(0, h - ch))
        return cv2.resize(img[y0:y0 + ch, x0:x0 + cw], size, interpolation=cv2.INTER_AREA)
