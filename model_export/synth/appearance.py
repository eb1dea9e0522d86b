"""Procedural appearance: textures (solid, noise, stripes, checkers, labels, photo patches),
vertex-colour fields and materials.

Evaluation objects are mostly plain (a brown ape, a yellow can, a green
hole punch), so a large share of objects is deliberately low-texture:
one colour with faint shading noise, sometimes a small label.
"""

from __future__ import annotations

import cv2
import numpy as np

from .mesh import Material, Mesh
from .photos import PhotoBank

TEX = 256
_FONTS = [cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX,
          cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_PLAIN, cv2.FONT_HERSHEY_SCRIPT_SIMPLEX]
_LETTERS = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789 "))


def random_color(rng: np.random.Generator, kind: str | None = None) -> np.ndarray:
    """An object-like RGB colour in [0,1]: neutrals, earthy tones or saturated plastics."""
    kind = kind or str(rng.choice(["neutral", "earth", "vivid", "vivid", "pastel"]))
    if kind == "neutral":
        h, s, v = rng.uniform(0, 1), rng.uniform(0, 0.12), rng.uniform(0.08, 0.95)
    elif kind == "earth":
        h, s, v = rng.uniform(0.02, 0.16), rng.uniform(0.35, 0.85), rng.uniform(0.2, 0.7)
    elif kind == "pastel":
        h, s, v = rng.uniform(0, 1), rng.uniform(0.15, 0.4), rng.uniform(0.7, 0.98)
    else:
        h, s, v = rng.uniform(0, 1), rng.uniform(0.5, 1.0), rng.uniform(0.35, 0.95)
    hsv = np.array([[[h * 180, s * 255, v * 255]]], np.float32)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255


def fractal_noise(rng: np.random.Generator, size: int = TEX, beta: float = 2.0,
                  lowest: float = 2.0) -> np.ndarray:
    """Tileable 1/f^beta noise in [0, 1] (FFT synthesis, so it wraps around u and v)."""
    f = np.fft.fftfreq(size)[:, None] ** 2 + np.fft.fftfreq(size)[None, :] ** 2
    f = np.sqrt(f) * size
    amp = np.where(f >= lowest, 1.0 / np.maximum(f, 1e-6) ** (beta / 2), 0.0)
    spec = amp * np.exp(2j * np.pi * rng.random((size, size)))
    n = np.fft.ifft2(spec).real
    n = (n - n.min()) / max(n.max() - n.min(), 1e-9)
    return n.astype(np.float32)


def _lerp(a, b, t):
    return a[None, None, :] * (1 - t[..., None]) + b[None, None, :] * t[..., None]


def solid_texture(rng, color=None, noise: float | None = None) -> np.ndarray:
    c = random_color(rng) if color is None else np.asarray(color, np.float32)
    noise = rng.uniform(0.0, 0.06) if noise is None else noise
    t = fractal_noise(rng, TEX, beta=rng.uniform(1.5, 3.0)) - 0.5
    return np.clip(c[None, None, :] * (1 + noise * 2 * t[..., None]), 0, 1)


def noise_texture(rng) -> np.ndarray:
    t = fractal_noise(rng, TEX, beta=rng.uniform(1.2, 3.5), lowest=rng.uniform(1, 6))
    if rng.random() < 0.4:  # blotches (camouflage-like)
        t = 1 / (1 + np.exp(-(t - rng.uniform(0.35, 0.65)) * rng.uniform(10, 40)))
    return _lerp(random_color(rng), random_color(rng), t)


def stripe_texture(rng) -> np.ndarray:
    y, x = np.mgrid[0:TEX, 0:TEX] / TEX
    direction = rng.choice(["u", "v", "diag"])
    n = int(rng.integers(2, 16))
    coord = {"u": x, "v": y, "diag": x + y}[direction] * n
    duty = rng.uniform(0.2, 0.8)
    hard = rng.random() < 0.7
    t = (coord % 1.0 < duty).astype(np.float32) if hard else 0.5 + 0.5 * np.sin(2 * np.pi * coord)
    return _lerp(random_color(rng), random_color(rng), t.astype(np.float32))


def checker_texture(rng) -> np.ndarray:
    y, x = np.mgrid[0:TEX, 0:TEX] / TEX
    nu, nv = int(rng.integers(2, 12)), int(rng.integers(2, 12))
    t = ((np.floor(x * nu) + np.floor(y * nv)) % 2).astype(np.float32)
    return _lerp(random_color(rng), random_color(rng), t)


def photo_texture(rng, photos: PhotoBank) -> np.ndarray:
    return photos.patch(rng, (TEX, TEX)).astype(np.float32) / 255


def add_label(rng, tex: np.ndarray, photos: PhotoBank | None = None) -> np.ndarray:
    """A printed-label patch: coloured rectangle with text lines, shapes or a photo."""
    tex = tex.copy()
    w = int(rng.uniform(0.2, 0.7) * TEX)
    h = int(rng.uniform(0.12, 0.5) * TEX)
    x0, y0 = int(rng.integers(0, TEX - w)), int(rng.integers(0, TEX - h))
    if photos is not None and rng.random() < 0.3:
        patch = photos.patch(rng, (w, h)).astype(np.float32) / 255
    else:
        patch = np.empty((h, w, 3), np.uint8)
        patch[:] = to_uint8(random_color(rng))
        ink = to_uint8(random_color(rng))
        for _ in range(int(rng.integers(1, 5))):
            txt = "".join(rng.choice(_LETTERS, int(rng.integers(3, 12))))
            scale = rng.uniform(0.3, 1.2)
            org = (int(rng.integers(0, max(w - 10, 1))), int(rng.integers(10, max(h, 11))))
            cv2.putText(patch, txt, org, int(rng.choice(_FONTS)), scale, tuple(map(int, ink)),
                        int(rng.integers(1, 3)), cv2.LINE_AA)
        if rng.random() < 0.5:
            c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            cv2.circle(patch, c, int(rng.integers(3, max(4, h // 2))),
                       tuple(map(int, to_uint8(random_color(rng)))), -1, cv2.LINE_AA)
        patch = patch.astype(np.float32) / 255
    tex[y0:y0 + h, x0:x0 + w] = patch
    return tex


def band_texture(rng, n: int) -> np.ndarray:
    """n horizontal bands of solid colours (one per part of a primitive union)."""
    tex = np.empty((TEX, TEX, 3), np.float32)
    edges = np.linspace(0, TEX, n + 1).astype(int)
    for k in range(n):
        # uv v = 0 is the bottom row: band k covers v in [k/n, (k+1)/n)
        r1, r0 = TEX - edges[k], TEX - edges[k + 1]
        tex[r0:r1] = solid_texture(rng)[r0:r1]
    return tex


def vertex_color_field(rng, vertices: np.ndarray) -> np.ndarray:
    """Smooth 3D colour field over the vertices (vertex-coloured, LINEMOD-like objects)."""
    c1, c2 = random_color(rng), random_color(rng)
    t = np.zeros(len(vertices))
    for _ in range(4):
        w = rng.normal(size=3) * rng.uniform(0.5, 4.0)
        t += np.sin(vertices @ w + rng.uniform(0, 2 * np.pi))
    t = (t - t.min()) / max(np.ptp(t), 1e-9)
    if rng.random() < 0.5:  # nearly plain: a faint variation only
        t = 0.5 + (t - 0.5) * rng.uniform(0.0, 0.2)
    return (c1[None] * (1 - t[:, None]) + c2[None] * t[:, None]).astype(np.float32)


def random_material(rng) -> Material:
    if rng.random() < 0.5:
        return Material(float(rng.uniform(0.0, 0.1)), float(rng.uniform(4, 16)))
    return Material(float(rng.uniform(0.1, 0.6)), float(rng.uniform(8, 96)))


def to_uint8(tex: np.ndarray) -> np.ndarray:
    return np.clip(np.round(tex * 255), 0, 255).astype(np.uint8)


def apply_appearance(rng: np.random.Generator, mesh: Mesh, photos: PhotoBank | None = None, *,
                     plain_prob: float = 0.4, n_parts: int = 0) -> tuple[Mesh, str]:
    """Mesh with a procedural texture or vertex colours and a material; returns (mesh, style)."""
    mat = random_material(rng)
    r = rng.random()
    if mesh.uv is None or (r < 0.12 and len(mesh.vertices) >= 1000):
        return mesh.copy_with(colors=vertex_color_field(rng, mesh.vertices), texture=None,
                              material=mat), "vertex_color"
    if rng.random() < plain_prob:
        tex = solid_texture(rng)
        style = "plain"
        if rng.random() < 0.2:
            tex, style = add_label(rng, tex), "plain_label"
    elif n_parts > 1 and rng.random() < 0.5:
        tex, style = band_texture(rng, n_parts), "parts"
    else:
        kinds = ["noise", "stripes", "checkers", "photo", "solid"]
        probs = np.array([0.25, 0.2, 0.12, 0.18 if photos is not None else 0.0, 0.25])
        style = str(rng.choice(kinds, p=probs / probs.sum()))
        tex = {"noise": noise_texture, "stripes": stripe_texture, "checkers": checker_texture,
               "solid": solid_texture}.get(style, lambda g: photo_texture(g, photos))(rng)
        for _ in range(int(rng.integers(0, 3))):
            tex = add_label(rng, tex, photos)
    return mesh.copy_with(texture=to_uint8(tex), colors=None, material=mat), style
