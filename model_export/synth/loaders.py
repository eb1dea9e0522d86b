"""Mesh loaders: PLY (binary/ASCII; per-vertex uv + texture, or vertex colours) and OBJ+MTL.

* HOPE (`assets/meshes/hope/obj_0000NN.ply`): binary PLY, mm, per-vertex
  `texture_u/texture_v` and `comment TextureFile obj_0000NN.jpg`.
* YCB (`assets/meshes/ycb/<name>/textured.obj`): OBJ with `v/vt/vn` faces and
  one texture atlas through `textured.mtl` (`map_Kd`), metres.
* Vertex-coloured PLY (BOP-style `red green blue [alpha]`, e.g. LINEMOD).

Units never matter downstream: `mesh.normalise` maps every mesh into the
unit sphere and keeps the source-unit `ObjectFrame` (plus `units`) on it.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from .mesh import Mesh

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def read_image_rgb(path: str | Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _parse_ply_header(raw: bytes):
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError("not a PLY file")
    body = raw.index(b"\n", end) + 1
    lines = raw[:end].decode("latin-1").splitlines()
    fmt, comments, elements = None, [], []
    for line in lines[1:]:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] in ("comment", "obj_info"):
            comments.append(line.split(None, 1)[1] if len(tok) > 1 else "")
        elif tok[0] == "element":
            elements.append({"name": tok[1], "count": int(tok[2]), "props": []})
        elif tok[0] == "property":
            if tok[1] == "list":
                elements[-1]["props"].append((tok[4], "list", _PLY_TYPES[tok[2]],
                                              _PLY_TYPES[tok[3]]))
            else:
                elements[-1]["props"].append((tok[2], _PLY_TYPES[tok[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ValueError(f"unsupported PLY format {fmt}")
    return fmt, comments, elements, body


def _triangulate(polys: list[np.ndarray]) -> np.ndarray:
    tris = []
    for p in polys:
        for k in range(1, len(p) - 1):
            tris.append((p[0], p[k], p[k + 1]))
    return np.asarray(tris, np.int64).reshape(-1, 3)


def _read_ply_binary(raw: bytes, offset: int, elements, endian: str) -> dict:
    data = {}
    for el in elements:
        props = el["props"]
        if all(len(p) == 2 for p in props):
            dt = np.dtype([(p[0], endian + p[1]) for p in props])
            arr = np.frombuffer(raw, dt, el["count"], offset)
            offset += dt.itemsize * el["count"]
            data[el["name"]] = arr
            continue
        if len(props) == 1 and props[0][1] == "list":
            _, _, ct, it = props[0]
            # fast path: every polygon is a triangle
            dt = np.dtype([("n", endian + ct), ("i", endian + it, 3)])
            if el["count"] and offset + dt.itemsize * el["count"] <= len(raw):
                arr = np.frombuffer(raw, dt, el["count"], offset)
                if np.all(arr["n"] == 3):
                    data[el["name"]] = arr["i"].astype(np.int64)
                    offset += dt.itemsize * el["count"]
                    continue
            polys = []
            cdt, idt = np.dtype(endian + ct), np.dtype(endian + it)
            for _ in range(el["count"]):
                n = int(np.frombuffer(raw, cdt, 1, offset)[0])
                offset += cdt.itemsize
                polys.append(np.frombuffer(raw, idt, n, offset).astype(np.int64))
                offset += idt.itemsize * n
            data[el["name"]] = _triangulate(polys)
            continue
        raise ValueError(f"unsupported PLY element layout for {el['name']}")
    return data


def _read_ply_ascii(raw: bytes, offset: int, elements) -> dict:
    lines = raw[offset:].decode("latin-1").split("\n")
    pos, data = 0, {}
    for el in elements:
        rows = [ln for ln in lines[pos:pos + el["count"]]]
        pos += el["count"]
        props = el["props"]
        if all(len(p) == 2 for p in props):
            vals = np.array([r.split() for r in rows], dtype=np.float64).reshape(el["count"], -1)
            dt = np.dtype([(p[0], p[1]) for p in props])
            arr = np.empty(el["count"], dt)
            for k, p in enumerate(props):
                arr[p[0]] = vals[:, k]
            data[el["name"]] = arr
        elif len(props) == 1 and props[0][1] == "list":
            polys = [np.array(r.split()[1:], np.int64) for r in rows]
            data[el["name"]] = _triangulate(polys)
        else:
            raise ValueError(f"unsupported PLY element layout for {el['name']}")
    return data


def load_ply(path: str | Path, *, texture: str | Path | None = None, units: str = "") -> Mesh:
    """PLY mesh with optional normals, per-vertex uv (+ texture image) and vertex colours.

    The texture is `texture`, else the header's `TextureFile` comment resolved
    next to the file.
    """
    path = Path(path)
    raw = path.read_bytes()
    fmt, comments, elements, body = _parse_ply_header(raw)
    if fmt == "ascii":
        data = _read_ply_ascii(raw, body, elements)
    else:
        data = _read_ply_binary(raw, body, elements, "<" if fmt.endswith("little_endian") else ">")
    vx = data["vertex"]
    names = vx.dtype.names
    V = np.stack([vx["x"], vx["y"], vx["z"]], 1).astype(np.float64)
    F = data.get("face", np.zeros((0, 3), np.int64))
    N = np.stack([vx["nx"], vx["ny"], vx["nz"]], 1) if "nx" in names else None
    uv = None
    for un, vn in (("texture_u", "texture_v"), ("s", "t"), ("u", "v")):
        if un in names and vn in names:
            uv = np.stack([vx[un], vx[vn]], 1).astype(np.float32)
            break
    colors = None
    for r, g, b in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green",
                                                                 "diffuse_blue")):
        if r in names:
            c = np.stack([vx[r], vx[g], vx[b]], 1).astype(np.float32)
            colors = c / 255.0 if vx[r].dtype.kind in "ui" or c.max() > 1.0 else c
            break
    tex = None
    if texture is None:
        for c in comments:
            m = re.match(r"\s*TextureFile\s+(\S+)", c)
            if m:
                texture = path.parent / m.group(1)
    if texture is not None and uv is not None:
        tex = read_image_rgb(texture)
    if N is not None:
        n = np.linalg.norm(N, axis=1, keepdims=True)
        N = None if np.any(n < 1e-6) else N / n
    return Mesh(V, F, N, uv, colors, tex, units=units, name=path.stem)


def write_ply(path: str | Path, mesh: Mesh, *, binary: bool = True) -> Path:
    """Write positions, normals, vertex colours (uchar) and uv; for tests and exports."""
    path = Path(path)
    cols = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    if mesh.uv is not None:
        cols += [("texture_u", "f4"), ("texture_v", "f4")]
    if mesh.colors is not None:
        cols += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    arr = np.empty(len(mesh.vertices), np.dtype([(n, "<" + t) for n, t in cols]))
    for k, n in enumerate("xyz"):
        arr[n] = mesh.vertices[:, k]
        arr["n" + n] = mesh.normals[:, k]
    if mesh.uv is not None:
        arr["texture_u"], arr["texture_v"] = mesh.uv[:, 0], mesh.uv[:, 1]
    if mesh.colors is not None:
        c = np.clip(np.round(mesh.colors * 255), 0, 255).astype(np.uint8)
        arr["red"], arr["green"], arr["blue"] = c[:, 0], c[:, 1], c[:, 2]
    tnames = {"f4": "float", "u1": "uchar"}
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
              f"element vertex {len(arr)}"]
    header += [f"property {tnames[t]} {n}" for n, t in cols]
    header += [f"element face {len(mesh.faces)}", "property list uchar int vertex_indices",
               "end_header"]
    with path.open("wb") as fh:
        fh.write(("\n".join(header) + "\n").encode())
        if binary:
            fh.write(arr.tobytes())
            fd = np.empty(len(mesh.faces), np.dtype([("n", "u1"), ("i", "<i4", 3)]))
            fd["n"], fd["i"] = 3, mesh.faces
            fh.write(fd.tobytes())
        else:
            for row in arr:
                fh.write((" ".join(str(x) for x in row) + "\n").encode())
            for f in mesh.faces:
                fh.write(f"3 {f[0]} {f[1]} {f[2]}\n".encode())
    return path


def _parse_mtl(path: Path) -> dict[str, dict]:
    mats: dict[str, dict] = {}
    cur = None
    for line in path.read_text(errors="replace").splitlines():
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "newmtl":
            cur = mats.setdefault(tok[1], {})
        elif cur is not None and tok[0] == "map_Kd":
            cur["map_Kd"] = path.parent / line.split(None, 1)[1].strip()
        elif cur is not None and tok[0] == "Kd":
            cur["Kd"] = np.array(tok[1:4], np.float32)
    return mats


def load_obj(path: str | Path, *, units: str = "") -> Mesh:
    """Wavefront OBJ (triangles or polygons, `v`, `v/vt`, `v//vn`, `v/vt/vn`) with its MTL texture.

    Vertices are split per distinct (v, vt, vn) corner so uv seams stay sharp.
    A material with only `Kd` becomes vertex colours.
    """
    path = Path(path)
    text = path.read_text(errors="replace")
    fast = _obj_fast(text)
    if fast is not None:
        V, VT, VN, keys, F, mtllib, mat_of_corner = fast
    else:
        V, VT, VN, keys, F, mtllib, mat_of_corner = _obj_slow(text)
    pos = V[keys[:, 0]]
    uv = VT[keys[:, 1]].astype(np.float32) if len(VT) and np.all(keys[:, 1] >= 0) else None
    normals = None
    if len(VN) and np.all(keys[:, 2] >= 0):
        normals = VN[keys[:, 2]]
        n = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = None if np.any(n < 1e-6) else normals / n
    tex, colors = None, None
    if mtllib is not None and (path.parent / mtllib).exists():
        mats = _parse_mtl(path.parent / mtllib)
        used = [m for m in dict.fromkeys(mat_of_corner) if m in mats]
        tex_mats = [m for m in used if "map_Kd" in mats[m]]
        if tex_mats and uv is not None:
            tex = read_image_rgb(mats[tex_mats[0]]["map_Kd"])
        elif used and any("Kd" in mats[m] for m in used):
            colors = np.stack([mats.get(m, {}).get("Kd", np.ones(3, np.float32))
                               for m in mat_of_corner]).astype(np.float32)
    return Mesh(pos, F, normals, uv if tex is not None else None, colors, tex, units=units,
                name=path.parent.name if path.stem == "textured" else path.stem)


def _floats(lines: list[str], k: int) -> np.ndarray:
    if not lines:
        return np.zeros((0, k))
    vals = np.fromstring(" ".join(ln.split(None, 1)[1] if " " in ln else "" for ln in lines),
                         sep=" ")
    if len(vals) == k * len(lines):  # exactly k numbers per line: one vectorised parse
        return vals.reshape(-1, k)
    rows = [ln.split()[1:k + 1] for ln in lines]
    return np.asarray(rows, np.float64).reshape(-1, k)


def _obj_fast(text: str):
    """Vectorised parse for the common case: one material, triangles written `a/b/c`."""
    buckets: dict[str, list[str]] = {"v ": [], "vt": [], "vn": [], "f ": [], "us": [], "mt": []}
    for ln in text.split("\n"):
        b = buckets.get(ln[:2])
        if b is not None:
            b.append(ln)
    fl = buckets["f "]
    usemtl = [ln for ln in buckets["us"] if ln.startswith("usemtl")]
    if not fl or len({ln.strip() for ln in usemtl}) > 1:
        return None
    body = " ".join(ln[2:] for ln in fl)
    toks = body.split()
    if len(toks) != 3 * len(fl) or body.count("/") != 2 * len(toks) or "//" in body:
        return None
    idx = np.fromstring(body.replace("/", " "), dtype=np.int64, sep=" ")
    if len(idx) != 3 * len(toks):
        return None
    idx = idx.reshape(-1, 3)
    if np.any(idx <= 0):
        return None
    V = _floats(buckets["v "], 3)
    VT = _floats([ln for ln in buckets["vt"] if ln.startswith("vt ")], 2)
    VN = _floats([ln for ln in buckets["vn"] if ln.startswith("vn ")], 3)
    idx = idx - 1
    dims = idx.max(0) + 1
    code = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
    ucode, inv = np.unique(code, return_inverse=True)
    keys = np.stack([ucode // (dims[1] * dims[2]), (ucode // dims[2]) % dims[1],
                     ucode % dims[2]], 1)
    F = inv.reshape(-1, 3)
    mtllib = next((ln.split(None, 1)[1].strip() for ln in buckets["mt"]
                   if ln.startswith("mtllib")), None)
    mat = next((ln.split()[1] for ln in usemtl if len(ln.split()) > 1), None)
    return V, VT, VN, keys, F, mtllib, [mat] * len(keys)


def _obj_slow(text: str):
    vs, vts, vns, corners, polys = [], [], [], {}, []
    mtllib, mat_of_corner, cur_mat = None, [], None
    for line in text.splitlines():
        if not line or line[0] == "#":
            continue
        tok = line.split()
        if not tok:
            continue
        key = tok[0]
        if key == "v":
            vs.append(tok[1:4])
        elif key == "vt":
            vts.append(tok[1:3])
        elif key == "vn":
            vns.append(tok[1:4])
        elif key == "f":
            poly = []
            for c in tok[1:]:
                parts = c.split("/")
                vi = int(parts[0])
                ti = int(parts[1]) if len(parts) > 1 and parts[1] else 0
                ni = int(parts[2]) if len(parts) > 2 and parts[2] else 0
                # negative indices count from the end of the lists read so far
                vi = vi - 1 if vi > 0 else len(vs) + vi
                ti = ti - 1 if ti > 0 else (len(vts) + ti if ti < 0 else -1)
                ni = ni - 1 if ni > 0 else (len(vns) + ni if ni < 0 else -1)
                k = (vi, ti, ni)
                idx = corners.get(k)
                if idx is None:
                    idx = corners[k] = len(corners)
                    mat_of_corner.append(cur_mat)
                poly.append(idx)
            polys.append(poly)
        elif key == "mtllib":
            mtllib = line.split(None, 1)[1].strip()
        elif key == "usemtl":
            cur_mat = tok[1] if len(tok) > 1 else None
    V = np.asarray(vs, np.float64)
    VT = np.asarray(vts, np.float64).reshape(-1, 2)
    VN = np.asarray(vns, np.float64).reshape(-1, 3)
    keys = np.asarray(list(corners.keys()), np.int64).reshape(-1, 3)
    F = _triangulate([np.asarray(p) for p in polys])
    return V, VT, VN, keys, F, mtllib, mat_of_corner
