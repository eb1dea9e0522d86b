"""Triangle meshes for the synthetic data engine.

A `Mesh` holds per-vertex attributes only (positions, normals, optional uv
and colour); loaders split vertices along uv seams so one index buffer
serves every attribute.  `normalise` maps a mesh into the unit sphere of its
`service.geometry.ObjectFrame` (derived from the axis-aligned box, exactly as
the service derives the frame from a user's box), so every object the
renderer sees has centre 0, diameter 2 and a known up axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from service.geometry import ObjectFrame


@dataclass
class Material:
    specular: float = 0.15  # Blinn-Phong specular strength
    shininess: float = 24.0


@dataclass
class Mesh:
    vertices: np.ndarray  # (N,3) float64
    faces: np.ndarray  # (M,3) int32
    normals: np.ndarray | None = None  # (N,3) float32 unit
    uv: np.ndarray | None = None  # (N,2) float32, v = 0 at the bottom row of the texture
    colors: np.ndarray | None = None  # (N,3) float32 in [0,1]
    texture: np.ndarray | None = None  # (H,W,3) uint8 RGB
    material: Material = field(default_factory=Material)
    frame: ObjectFrame | None = None  # source units frame (set by `normalise`)
    units: str = ""
    name: str = ""

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, np.int32).reshape(-1, 3)
        if self.normals is None:
            self.normals = vertex_normals(self.vertices, self.faces)
        self.normals = np.ascontiguousarray(self.normals, np.float32).reshape(-1, 3)
        if self.uv is not None:
            self.uv = np.ascontiguousarray(self.uv, np.float32).reshape(-1, 2)
        if self.colors is not None:
            self.colors = np.ascontiguousarray(self.colors, np.float32).reshape(-1, 3)
        if self.texture is not None:
            self.texture = np.ascontiguousarray(self.texture, np.uint8)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @property
    def textured(self) -> bool:
        return self.texture is not None and self.uv is not None

    def copy_with(self, **kw) -> Mesh:
        return replace(self, **kw)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, weld: bool = True) -> np.ndarray:
    """Area-weighted vertex normals; `weld` shares normals across duplicated (seam) vertices."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if weld and len(v):
        _, inv = np.unique(np.round(v, 7), axis=0, return_inverse=True)
        inv = inv.reshape(-1)
    else:
        inv = np.arange(len(v))
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    acc = np.zeros((inv.max() + 1 if len(inv) else 0, 3))
    for k in range(3):
        np.add.at(acc, inv[f[:, k]], fn)
    n = acc[inv]
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(norm > 1e-20, n / np.maximum(norm, 1e-20), np.array([0.0, 0.0, 1.0]))
    return n.astype(np.float32)


def concatenate(meshes: list[Mesh], name: str = "") -> Mesh:
    """Union of meshes that share one texture (or none); colours default to white."""
    offs = np.cumsum([0] + [len(m.vertices) for m in meshes])
    faces = np.concatenate([m.faces + o for m, o in zip(meshes, offs[:-1], strict=True)])
    any_uv = any(m.uv is not None for m in meshes)
    any_col = any(m.colors is not None for m in meshes)
    uv = (np.concatenate([m.uv if m.uv is not None else np.zeros((len(m.vertices), 2), np.float32)
                          for m in meshes]) if any_uv else None)
    col = (np.concatenate([m.colors if m.colors is not None
                           else np.ones((len(m.vertices), 3), np.float32) for m in meshes])
           if any_col else None)
    return Mesh(np.concatenate([m.vertices for m in meshes]), faces,
                np.concatenate([m.normals for m in meshes]), uv, col, meshes[0].texture,
                meshes[0].material, name=name or meshes[0].name)


def normalise(mesh: Mesh, up=(0.0, 0.0, 1.0)) -> Mesh:
    """Mesh in the unit sphere of its ObjectFrame (from its axis-aligned box), frame recorded.

    `ObjectFrame.from_box` is the frame the service builds from a user's box
    (BOP `models_info` boxes at evaluation), so training crops scale objects
    the same way evaluation crops do.
    """
    v = mesh.vertices
    lo, hi = v.min(0), v.max(0)
    frame = ObjectFrame.from_box((lo + hi) / 2, np.maximum(hi - lo, 1e-9), up)
    return mesh.copy_with(vertices=frame.normalise_points(v), frame=frame)


def to_vertex_colors(mesh: Mesh) -> np.ndarray:
    """Per-vertex albedo sampled from the texture (nearest texel) or the vertex colours."""
    if mesh.textured:
        h, w = mesh.texture.shape[:2]
        col = np.clip((mesh.uv[:, 0] * w).astype(int), 0, w - 1)
        row = np.clip(((1.0 - mesh.uv[:, 1]) * h).astype(int), 0, h - 1)
        return mesh.texture[row, col].astype(np.float32) / 255.0
    if mesh.colors is not None:
        return mesh.colors
    return np.ones((len(mesh.vertices), 3), np.float32)
