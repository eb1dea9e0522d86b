"""A small, vectorised PLY reader (ascii, binary_little_endian, binary_big_endian).

Enough for BOP models (`x y z [nx ny nz] [red green blue [alpha]] [texture_u texture_v]`,
faces as `property list uchar int vertex_indices`).  Faces with a constant vertex count
are read in one `numpy` call; mixed polygons fall back to a per-face loop and are
fan-triangulated.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_UV_NAMES = (("texture_u", "texture_v"), ("u", "v"), ("s", "t"), ("texture_s", "texture_t"))
_FACE_NAMES = ("vertex_indices", "vertex_index")


@dataclass
class PlyMesh:
    vertices: np.ndarray  # (N, 3) float64
    faces: np.ndarray  # (M, 3) int64, possibly empty
    normals: np.ndarray | None = None  # (N, 3) float64
    colors: np.ndarray | None = None  # (N, 3) uint8 RGB
    uv: np.ndarray | None = None  # (N, 2) float64 per-vertex texture coordinates
    texture_file: str | None = None  # from `comment TextureFile NAME`
    elements: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # raw properties


@dataclass
class _Prop:
    name: str
    dtype: str  # numpy type code without byte order
    count_dtype: str | None = None  # set for list properties


@dataclass
class _Element:
    name: str
    count: int
    props: list[_Prop] = field(default_factory=list)


def _parse_header(f) -> tuple[str, list[_Element], list[str]]:
    if f.readline().strip() != b"ply":
        raise ValueError("not a PLY file")
    fmt, elements, comments = None, [], []
    while True:
        line = f.readline()
        if not line:
            raise ValueError("PLY header has no end_header")
        words = line.decode("ascii", "replace").split()
        if not words:
            continue
        key = words[0]
        if key == "end_header":
            break
        if key == "format":
            fmt = words[1]
        elif key in ("comment", "obj_info"):
            comments.append(" ".join(words[1:]))
        elif key == "element":
            elements.append(_Element(words[1], int(words[2])))
        elif key == "property":
            if not elements:
                raise ValueError("PLY property before any element")
            if words[1] == "list":
                elements[-1].props.append(_Prop(words[4], _TYPES[words[3]], _TYPES[words[2]]))
            else:
                elements[-1].props.append(_Prop(words[2], _TYPES[words[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ValueError(f"unsupported PLY format {fmt!r}")
    return fmt, elements, comments


def _read_binary(buf: memoryview, pos: int, el: _Element, order: str):
    """Returns ({prop: array}, new position).  List properties become (count, n) arrays when
    every row has the same length, else a list of 1D arrays."""
    if not any(p.count_dtype for p in el.props):
        dt = np.dtype([(p.name, order + p.dtype) for p in el.props])
        arr = np.frombuffer(buf, dt, el.count, pos)
        return {p.name: arr[p.name] for p in el.props}, pos + el.count * dt.itemsize
    if el.count == 0:
        return {p.name: np.zeros((0, 0)) for p in el.props}, pos
    # Fast path: assume each list has the length found in the first row, then verify.
    fields, probe = [], pos
    for p in el.props:
        if p.count_dtype:
            n = int(np.frombuffer(buf, order + p.count_dtype, 1, probe)[0])
            probe += np.dtype(p.count_dtype).itemsize + n * np.dtype(p.dtype).itemsize
            fields += [(p.name + "#n", order + p.count_dtype), (p.name, order + p.dtype, (n,))]
        else:
            probe += np.dtype(p.dtype).itemsize
            fields.append((p.name, order + p.dtype))
    dt = np.dtype(fields)
    if pos + el.count * dt.itemsize <= len(buf):
        arr = np.frombuffer(buf, dt, el.count, pos)
        ok = all(np.all(arr[p.name + "#n"] == dt[p.name].shape[0])
                 for p in el.props if p.count_dtype)
        if ok:
            return {p.name: arr[p.name] for p in el.props}, pos + el.count * dt.itemsize
    out: dict[str, list] = {p.name: [] for p in el.props}
    for _ in range(el.count):
        for p in el.props:
            if p.count_dtype:
                n = int(np.frombuffer(buf, order + p.count_dtype, 1, pos)[0])
                pos += np.dtype(p.count_dtype).itemsize
                out[p.name].append(np.frombuffer(buf, order + p.dtype, n, pos))
                pos += n * np.dtype(p.dtype).itemsize
            else:
                out[p.name].append(np.frombuffer(buf, order + p.dtype, 1, pos)[0])
                pos += np.dtype(p.dtype).itemsize
    return {p.name: out[p.name] if p.count_dtype else np.asarray(out[p.name], p.dtype)
            for p in el.props}, pos


def _read_ascii(lines: list[bytes], el: _Element):
    rows = [ln.split() for ln in lines]
    widths = {len(r) for r in rows}
    if len(widths) == 1 and rows:
        table = np.array(b" ".join(lines).split(), dtype=np.float64).reshape(len(rows), -1)
        out, col = {}, 0
        for p in el.props:
            if p.count_dtype:
                n = int(table[0, col])
                if not np.all(table[:, col] == n):
                    break
                out[p.name] = table[:, col + 1:col + 1 + n].astype(p.dtype)
                col += 1 + n
            else:
                out[p.name] = table[:, col].astype(p.dtype)
                col += 1
        else:
            return out
    out = {p.name: [] for p in el.props}
    for r in rows:
        col = 0
        for p in el.props:
            if p.count_dtype:
                n = int(r[col])
                out[p.name].append(np.array(r[col + 1:col + 1 + n], float).astype(p.dtype))
                col += 1 + n
            else:
                out[p.name].append(float(r[col]))
                col += 1
    return {p.name: out[p.name] if p.count_dtype else np.asarray(out[p.name]).astype(p.dtype)
            for p in el.props}


def _triangulate(polys) -> np.ndarray:
    if isinstance(polys, np.ndarray):
        if polys.ndim == 2 and polys.shape[1] == 3:
            return polys.astype(np.int64)
        if polys.ndim == 2 and polys.shape[1] > 3:
            n = polys.shape[1]
            fan = [polys[:, [0, i, i + 1]] for i in range(1, n - 1)]
            return np.concatenate(fan).astype(np.int64)
        return np.zeros((0, 3), np.int64)
    tris = [[p[0], p[i], p[i + 1]] for p in polys for i in range(1, len(p) - 1)]
    return np.asarray(tris, np.int64).reshape(-1, 3)


def read_ply(path: str | Path) -> PlyMesh:
    """Read a PLY mesh or point cloud.  Vertices/normals/uv come back as float64."""
    data = Path(path).read_bytes()
    f = io.BytesIO(data)
    fmt, elements, comments = _parse_header(f)
    pos = f.tell()
    raw: dict[str, dict] = {}
    if fmt == "ascii":
        lines = [ln for ln in data[pos:].splitlines() if ln.strip()]
        start = 0
        for el in elements:
            raw[el.name] = _read_ascii(lines[start:start + el.count], el)
            start += el.count
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        buf = memoryview(data)
        for el in elements:
            raw[el.name], pos = _read_binary(buf, pos, el, order)

    v = raw.get("vertex", {})
    if not all(k in v for k in "xyz"):
        raise ValueError("PLY has no vertex x/y/z")

    def stack(*names, dtype=np.float64):
        if all(n in v for n in names):
            return np.stack([np.asarray(v[n]) for n in names], 1).astype(dtype)
        return None

    colors = stack("red", "green", "blue", dtype=np.uint8)
    if colors is None:
        colors = stack("diffuse_red", "diffuse_green", "diffuse_blue", dtype=np.uint8)
    uv = None
    for names in _UV_NAMES:
        uv = stack(*names)
        if uv is not None:
            break
    faces = np.zeros((0, 3), np.int64)
    fe = raw.get("face", {})
    for name in _FACE_NAMES:
        if name in fe:
            faces = _triangulate(fe[name])
            break
    texture = next((c.split(None, 1)[1] for c in comments
                    if c.lower().startswith("texturefile") and len(c.split()) > 1), None)
    return PlyMesh(vertices=stack("x", "y", "z"), faces=faces, normals=stack("nx", "ny", "nz"),
                   colors=colors, uv=uv, texture_file=texture, elements=raw)
