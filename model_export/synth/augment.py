"""Lighting, compositing and camera effects (white balance, exposure, colour jitter, blur,
sensor noise, JPEG)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .raster import composite_pass
from .render import Lights


def _unit_rows(v):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def random_lights(rng: np.random.Generator, *, up: np.ndarray | None = None,
                  toward: np.ndarray | None = None) -> Lights:
    """1–4 directional lights + ambient with random tints.

    Directions are unit vectors towards the light in whatever frame the caller
    uses; `up` biases the key light upwards (ceiling light), `toward` to the
    side the camera looks from (so lit faces are seen).
    """
    n = int(rng.integers(1, 5))
    d = rng.normal(size=(n, 3))
    if up is not None:
        d[0] = _unit_rows(d[0]) + 1.5 * np.asarray(up, float)
    if toward is not None:
        flip = (d @ np.asarray(toward, float)) < 0
        d[flip & (rng.random(n) < 0.8)] *= -1
    d = _unit_rows(d)
    temp = rng.normal(0, 0.06, size=(n, 3))
    key = rng.uniform(0.55, 1.1)
    inten = np.concatenate([[key], rng.uniform(0.05, 0.45, n - 1)])
    colors = np.clip(inten[:, None] * (1 + temp), 0, None)
    amb = rng.uniform(0.18, 0.55) * np.clip(1 + rng.normal(0, 0.05, 3), 0.8, 1.2)
    return Lights(amb, d, colors)


def composite(rgb: np.ndarray, ids: np.ndarray, background: np.ndarray, soft: float = 0.6,
              bbox=None) -> np.ndarray:
    """Render over a uint8 background with anti-aliased edges (3x3 Gaussian coverage as alpha,
    colours bled outwards); returns uint8.  Only `bbox` (x0, y0, x1, y1 inclusive; default:
    the rendered pixels' box) plus a one-pixel margin is touched."""
    out = np.array(background, np.uint8, copy=True)
    if bbox is None:
        ys, xs = np.nonzero(ids >= 0)
        if len(xs) == 0:
            return out
        bbox = (xs.min(), ys.min(), xs.max(), ys.max())
    composite_pass(rgb, ids, out, np.asarray(bbox, np.int64), float(soft), out)
    return out


@dataclass
class CameraStyle:
    """Per-camera (per capture session) colour response: white balance, exposure, gamma."""
    wb: np.ndarray
    exposure: float
    gamma: float

    @staticmethod
    def random(rng: np.random.Generator, strength: float = 1.0) -> CameraStyle:
        wb = np.exp(rng.normal(0, 0.08 * strength, 3))
        return CameraStyle(wb / wb.mean(), float(np.exp(rng.normal(0.05, 0.18 * strength))),
                           float(np.exp(rng.normal(0, 0.1 * strength))))

    def curves(self) -> np.ndarray:
        """(3,256) per-channel tone curves (uint8 in -> float out in [0,1])."""
        x = np.arange(256, dtype=np.float64) / 255.0
        return np.clip(x[None] * self.wb[:, None] * self.exposure, 0, 1) ** self.gamma


@dataclass
class EffectConfig:
    blur_prob: float = 0.3
    blur_sigma: tuple = (0.3, 1.1)
    motion_prob: float = 0.1
    noise_prob: float = 0.7
    noise_sigma: tuple = (0.002, 0.03)
    jitter_prob: float = 0.7
    jpeg_prob: float = 0.6
    jpeg_quality: tuple = (45, 95)
    sharpen_prob: float = 0.0  # unsharp mask (sigma 1 px) after the blur
    sharpen_amount: tuple = (0.3, 1.0)

    @staticmethod
    def mild() -> EffectConfig:
        """Support photos: cleaner captures."""
        return EffectConfig(0.2, (0.2, 0.8), 0.03, 0.6, (0.002, 0.012), 0.3, 0.6, (70, 95))

    @staticmethod
    def none() -> EffectConfig:
        """No effect at all (`active` is False): the default of optional extra passes."""
        return EffectConfig(0.0, (0.3, 1.1), 0.0, 0.0, (0.002, 0.03), 0.0, 0.0, (45, 95))

    @property
    def active(self) -> bool:
        """Whether any effect can fire (an inactive config draws nothing from the rng)."""
        return any(p > 0 for p in (self.blur_prob, self.motion_prob, self.noise_prob,
                                   self.jitter_prob, self.jpeg_prob, self.sharpen_prob))


_NOISE_BANK: np.ndarray | None = None


def noise_bank() -> np.ndarray:
    """A fixed 1024x1024x3 standard-normal field; samples take random windows of it (fast and
    deterministic: only the window offset comes from the sample's generator)."""
    global _NOISE_BANK
    if _NOISE_BANK is None:
        _NOISE_BANK = np.random.default_rng(12345).standard_normal((1024, 1024, 3)).astype(
            np.float32)
    return _NOISE_BANK


def _noise_patch(rng, shape) -> np.ndarray:
    bank = noise_bank()
    H, W = shape[:2]
    reps = (int(np.ceil(H / 1024)), int(np.ceil(W / 1024)))
    if reps != (1, 1):
        bank = np.tile(bank, reps + (1,))
    y, x = int(rng.integers(0, bank.shape[0] - H + 1)), int(rng.integers(0, bank.shape[1] - W + 1))
    p = bank[y:y + H, x:x + W]
    if rng.random() < 0.5:
        p = p[::-1]
    return p[..., rng.permutation(3)]


def _jitter_curves(rng, curves: np.ndarray, mean: float) -> np.ndarray:
    """Brightness and contrast jitter folded into the tone curves."""
    b = rng.uniform(0.75, 1.25)
    c = rng.uniform(0.7, 1.3)
    return np.clip((curves * b - mean * b) * c + mean * b, 0, 1)


def _saturation_hue(rng, img: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    sat = rng.uniform(0.6, 1.4)
    hsv[..., 1] = cv2.LUT(hsv[..., 1], np.clip(np.arange(256) * sat, 0, 255).astype(np.uint8))
    if rng.random() < 0.5:
        shift = int(rng.integers(-6, 7))
        hsv[..., 0] = cv2.LUT(hsv[..., 0], ((np.arange(256) + shift) % 180).astype(np.uint8))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def motion_kernel(rng, length: float) -> np.ndarray:
    k = int(np.ceil(length)) * 2 + 1
    ker = np.zeros((k, k), np.float32)
    c = k // 2
    a = rng.uniform(0, np.pi)
    dx, dy = np.cos(a) * length / 2, np.sin(a) * length / 2
    cv2.line(ker, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)),
                                                             int(round(c + dy))), 1.0, 1)
    return ker / ker.sum()


def camera_effects(rng: np.random.Generator, img: np.ndarray, cfg: EffectConfig | None = None,
                   style: CameraStyle | None = None) -> np.ndarray:
    """RGB (uint8, or float in [0,1]) -> uint8 RGB through a camera: white balance / exposure /
    gamma (style), brightness, contrast, saturation and hue jitter, blur, sensor noise, JPEG."""
    cfg = cfg or EffectConfig()
    if img.dtype == np.uint8:
        out = img
    else:
        out = np.clip(np.asarray(img, np.float32) * 255 + 0.5, 0, 255).astype(np.uint8)
    curves = style.curves() if style is not None else np.tile(np.arange(256) / 255.0, (3, 1))
    jitter = rng.random() < cfg.jitter_prob
    if jitter:
        curves = _jitter_curves(rng, curves, float(np.mean(cv2.mean(out)[:3])) / 255)
    if style is not None or jitter:
        lut = np.clip(np.round(curves * 255), 0, 255).astype(np.uint8)
        out = cv2.merge([cv2.LUT(out[..., c], lut[c]) for c in range(3)])
    if jitter:
        out = _saturation_hue(rng, out)
    if rng.random() < cfg.blur_prob:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(*cfg.blur_sigma))
    if rng.random() < cfg.motion_prob:
        out = cv2.filter2D(out, -1, motion_kernel(rng, rng.uniform(2, 6)))
    if cfg.sharpen_prob > 0 and rng.random() < cfg.sharpen_prob:
        out = unsharp(out, 1.0, rng.uniform(*cfg.sharpen_amount))
    if rng.random() < cfg.noise_prob:
        sigma = rng.uniform(*cfg.noise_sigma) * 255
        noisy = out.astype(np.float32)
        noisy += _noise_patch(rng, out.shape) * sigma
        out = np.clip(noisy, 0, 255).astype(np.uint8)
    if rng.random() < cfg.jpeg_prob:
        out = jpeg(out, int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1)))
    return np.ascontiguousarray(out)


def unsharp(img: np.ndarray, sigma: float, amount: float) -> np.ndarray:
    """uint8 RGB sharpened by an unsharp mask: img + amount · (img − Gaussian blur of img)."""
    soft = cv2.GaussianBlur(img, (0, 0), sigma).astype(np.float32)
    out = img.astype(np.float32) * (1.0 + amount) - soft * amount
    return np.clip(out, 0, 255).astype(np.uint8)


def jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    """uint8 RGB through a JPEG encode and decode at `quality`."""
    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
