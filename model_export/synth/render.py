"""Rendering API: posed mesh instances + lights + pinhole K -> RGB, instance ids, depth.

OpenCV convention throughout (design §2): `x_cam = R·x + t` (pose 3x4,
object -> camera), `pixel = K·x_cam / z`, pixel centres at integer
coordinates.  Vertex positions go through `service.geometry.transform_points`
and `project`, so the renderer and the geometry core agree by construction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.geometry import project, transform_points

from .mesh import Mesh
from .raster import raster_pass, shade_pass

NEAR = 1e-3
_NO_TEX = np.zeros((1, 1, 3), np.uint8)


@dataclass
class Lights:
    """Directional lights in the camera frame (unit vectors towards the light) plus ambient."""
    ambient: np.ndarray = field(default_factory=lambda: np.full(3, 0.35))
    directions: np.ndarray = field(default_factory=lambda: np.array([[0.3, -0.5, -0.8]]))
    colors: np.ndarray = field(default_factory=lambda: np.full((1, 3), 0.75))

    def __post_init__(self) -> None:
        self.ambient = np.asarray(self.ambient, np.float64).reshape(3)
        d = np.asarray(self.directions, np.float64).reshape(-1, 3)
        self.directions = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        self.colors = np.asarray(self.colors, np.float64).reshape(-1, 3)

    def rotated(self, R: np.ndarray) -> Lights:
        """The same lights seen from a camera rotated by R (old camera frame -> new)."""
        return Lights(self.ambient, self.directions @ np.asarray(R, float).T, self.colors)

    @staticmethod
    def flat() -> Lights:
        """Ambient only, intensity 1: renders the raw albedo (tests)."""
        return Lights(np.ones(3), np.zeros((0, 3)), np.zeros((0, 3)))


@dataclass
class Instance:
    mesh: Mesh
    pose: np.ndarray  # 3x4 object -> camera
    scale: float = 1.0  # uniform scale of the object in its own frame (instance size)


@dataclass
class Render:
    rgb: np.ndarray  # (H,W,3) float32, linear in [0, ~1]; background = 0 unless given
    ids: np.ndarray  # (H,W) int16 instance index, -1 = background
    depth: np.ndarray  # (H,W) float32 camera z, 0 = background
    bboxes: list = field(default_factory=list)  # per instance (x0,y0,x1,y1) pixel box or None

    def mask(self, inst: int = 0) -> np.ndarray:
        return self.ids == inst


@dataclass
class _Prepared:
    pix: np.ndarray
    z: np.ndarray
    pcam: np.ndarray
    bbox: np.ndarray | None


def _prepare(inst: Instance, K: np.ndarray, W: int, H: int) -> _Prepared:
    pcam = transform_points(inst.pose, inst.mesh.vertices * inst.scale)
    z = np.ascontiguousarray(pcam[:, 2])
    zmin = z.min() if len(z) else -1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        pix = np.ascontiguousarray(project(K, pcam))
    if zmin > NEAR:
        p = pix
    else:
        front = z > NEAR
        if not front.any():
            return _Prepared(pix, z, pcam, None)
        p = pix[front]
    lo, hi = p.min(0), p.max(0)
    x0, y0 = max(int(np.floor(lo[0])), 0), max(int(np.floor(lo[1])), 0)
    x1, y1 = min(int(np.ceil(hi[0])), W - 1), min(int(np.ceil(hi[1])), H - 1)
    bbox = None if (x0 > x1 or y0 > y1) else np.array([x0, y0, x1, y1], np.int64)
    return _Prepared(pix, z, np.ascontiguousarray(pcam), bbox)


def render(K: np.ndarray, size: tuple[int, int], instances: list[Instance],
           lights: Lights | None = None, *, shade: bool = True) -> Render:
    """Render instances with one shared z-buffer (correct mutual occlusion).

    `size` = (width, height).  With `shade=False` only ids and depth are
    computed (masks for layout and visibility).
    """
    W, H = int(size[0]), int(size[1])
    K = np.asarray(K, np.float64)
    lights = lights or Lights()
    zbuf = np.full((H, W), np.inf, np.float32)
    fbuf = np.full((H, W), -1, np.int32)
    ibuf = np.full((H, W), -1, np.int16)
    preps = []
    for k, inst in enumerate(instances):
        pr = _prepare(inst, K, W, H)
        preps.append(pr)
        if pr.bbox is not None:
            raster_pass(pr.pix, pr.z, inst.mesh.faces, np.int16(k), NEAR, zbuf, fbuf, ibuf)
    rgb = np.zeros((H, W, 3), np.float32)
    if shade:
        for k, (inst, pr) in enumerate(zip(instances, preps, strict=True)):
            if pr.bbox is None:
                continue
            m = inst.mesh
            R = np.asarray(inst.pose, float)[:, :3]
            ncam = np.ascontiguousarray(m.normals @ R.T.astype(np.float32))
            colors = m.colors if m.colors is not None else np.ones((len(m.vertices), 3),
                                                                    np.float32)
            tex = m.texture if m.textured else _NO_TEX
            uv = m.uv if m.uv is not None else np.zeros((len(m.vertices), 2), np.float32)
            shade_pass(pr.pix, pr.z, pr.pcam, ncam, uv, colors, tex, m.textured, m.faces,
                       np.int16(k), pr.bbox, fbuf, ibuf, lights.ambient, lights.directions,
                       lights.colors, float(m.material.specular), float(m.material.shininess),
                       rgb)
    zbuf[ibuf < 0] = 0.0  # background depth 0
    return Render(rgb, ibuf, zbuf, [pr.bbox for pr in preps])


def union_box(boxes) -> tuple | None:
    b = [x for x in boxes if x is not None]
    if not b:
        return None
    b = np.stack(b)
    return (b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max())


def silhouette(K: np.ndarray, size: tuple[int, int], inst: Instance) -> np.ndarray:
    """Boolean mask of one instance alone (unoccluded silhouette)."""
    return render(K, size, [inst], shade=False).ids == 0
