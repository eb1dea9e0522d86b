"""Procedural shape families (geometry only; appearance lives in `appearance.py`).

Every generator returns a `Mesh` (positions, faces, normals and uv) in an
arbitrary frame with +z as the object's up; `procedural.make_object` then
normalises it into the unit sphere.  Families:

* `superquadric` — boxes, pillows, cylinders, ellipsoids, with taper/bend;
* `primitive_union` — 2–5 attached parts (toy-like figures, tools);
* `revolution` — bottles, cups (open, with wall and handle), cans, vases, bowls;
* `extrusion` — extruded star/convex polygons with optional taper (prisms, punches);
* `blob` — lat-long spheres displaced by smooth random noise (stones, fruit);
* `torus` — rings with super-elliptic cross-sections.
"""

from __future__ import annotations

import numpy as np

from service.geometry import random_rotation

from .mesh import Mesh, concatenate


def _spow(x, p):
    return np.sign(x) * np.abs(x) ** p


def grid_faces(nv: int, nu: int) -> np.ndarray:
    """Faces of a (nv+1) x (nu+1) vertex grid (row-major), two triangles per cell."""
    i = np.arange(nv)[:, None] * (nu + 1) + np.arange(nu)[None, :]
    a, b, c, d = i, i + 1, i + nu + 1, i + nu + 2
    return np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3),
                           np.stack([b, c, d], -1).reshape(-1, 3)]).astype(np.int32)


def grid_mesh(P: np.ndarray, u_range=(0.0, 1.0), v_range=(0.0, 1.0), name="") -> Mesh:
    """Mesh of a parametric grid P (nv+1, nu+1, 3); uv spans the given ranges."""
    nv, nu = P.shape[0] - 1, P.shape[1] - 1
    u = np.linspace(*u_range, nu + 1)
    v = np.linspace(*v_range, nv + 1)
    uv = np.stack(np.meshgrid(u, v), -1).reshape(-1, 2)
    return Mesh(P.reshape(-1, 3), grid_faces(nv, nu), uv=uv, name=name)


def disk(radius_fn, z: float, n: int, up: bool, uv_center=(0.5, 0.5), uv_radius=0.5) -> Mesh:
    """Fan-triangulated cap at height z; `radius_fn(phi)` gives (x, y) of the rim."""
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rim = np.asarray(radius_fn(phi))
    V = np.concatenate([[[0.0, 0.0, z]], np.stack([rim[0], rim[1], np.full(n, z)], 1)])
    k = np.arange(n)
    F = np.stack([np.zeros(n, int), 1 + k, 1 + (k + 1) % n], 1)
    if not up:
        F = F[:, ::-1]
    r = np.maximum(np.abs(rim).max(), 1e-9)
    uv = np.concatenate([[uv_center], np.stack([uv_center[0] + uv_radius * rim[0] / r,
                                                uv_center[1] + uv_radius * rim[1] / r], 1)])
    N = np.tile([0.0, 0.0, 1.0 if up else -1.0], (n + 1, 1))
    return Mesh(V, F, N, uv)


# ---------------------------------------------------------------- superquadrics

def superquadric(rng: np.random.Generator, *, axes=None, e1=None, e2=None, res=(32, 64),
                 deform: bool = True) -> Mesh:
    a = np.asarray(axes if axes is not None else rng.uniform(0.3, 1.0, 3), float)
    e1 = rng.uniform(0.15, 2.0) if e1 is None else e1
    e2 = rng.uniform(0.15, 2.0) if e2 is None else e2
    nv, nu = res
    eta = np.linspace(-np.pi / 2, np.pi / 2, nv + 1)[:, None]
    om = np.linspace(-np.pi, np.pi, nu + 1)[None, :]
    x = a[0] * _spow(np.cos(eta), e1) * _spow(np.cos(om), e2)
    y = a[1] * _spow(np.cos(eta), e1) * _spow(np.sin(om), e2)
    z = a[2] * _spow(np.sin(eta), e1) * np.ones_like(om)
    if deform and rng.random() < 0.4:  # taper along z
        t = rng.uniform(-0.6, 0.6) * z / a[2]
        x, y = x * (1 + t), y * (1 + t)
    if deform and rng.random() < 0.25:  # bend about y
        k = rng.uniform(-0.5, 0.5) / a[2]
        if abs(k) > 1e-3:
            th = k * z
            x, z = 1 / k - (1 / k - x) * np.cos(th), (1 / k - x) * np.sin(th)
    P = np.stack([x, y, z], -1)
    return grid_mesh(P, name="superquadric")


# ---------------------------------------------------------------- revolution

def _profile(rng: np.random.Generator, kind: str, n: int = 48):
    """(z, r) profile samples from bottom to top for a surface of revolution."""
    z = np.linspace(0.0, 1.0, n)
    if kind == "bottle":
        body = rng.uniform(0.25, 0.45)
        neck = body * rng.uniform(0.25, 0.5)
        zs = rng.uniform(0.45, 0.7)  # shoulder start
        ze = zs + rng.uniform(0.1, 0.25)
        s = np.clip((z - zs) / max(ze - zs, 1e-3), 0, 1)
        s = s * s * (3 - 2 * s)
        r = body + (neck - body) * s
        r = r * (1 - 0.3 * np.exp(-((z - 0.02) / 0.03) ** 2))
        h = rng.uniform(1.8, 3.0) * body * 2
    elif kind == "can":
        body = rng.uniform(0.3, 0.5)
        r = np.full(n, body)
        rim = 0.04
        r = r * (1 - 0.06 * (np.exp(-(z / rim) ** 2) + np.exp(-((1 - z) / rim) ** 2)))
        h = rng.uniform(0.8, 2.2) * body * 2
    elif kind == "vase":
        c = rng.uniform(0.15, 0.45, 5)
        zc = np.linspace(0, 1, 5)
        r = np.interp(z, zc, c)
        r = np.convolve(np.pad(r, 4, mode="edge"), np.ones(9) / 9, mode="valid")
        h = rng.uniform(1.5, 3.0) * c.max() * 2
    elif kind == "bowl":
        rb = rng.uniform(0.2, 0.35)
        rt = rng.uniform(0.45, 0.6)
        r = rb + (rt - rb) * np.sqrt(z)
        h = rng.uniform(0.3, 0.6) * rt * 2
    else:  # cup
        rb = rng.uniform(0.25, 0.4)
        rt = rb * rng.uniform(1.0, 1.35)
        r = rb + (rt - rb) * z
        h = rng.uniform(0.9, 1.6) * rt * 2
    return z * h, r


def revolution(rng: np.random.Generator, kind: str | None = None, nu: int = 64) -> Mesh:
    kind = kind or str(rng.choice(["bottle", "can", "vase", "bowl", "cup"]))
    z, r = _profile(rng, kind)
    phi = np.linspace(0, 2 * np.pi, nu + 1)
    open_top = kind in ("cup", "bowl")

    def surf(zz, rr, v_range):
        P = np.stack([rr[:, None] * np.cos(phi)[None], rr[:, None] * np.sin(phi)[None],
                      np.repeat(zz[:, None], nu + 1, 1)], -1)
        return grid_mesh(P, v_range=v_range)

    parts = [surf(z, r, (0.0, 0.8 if open_top else 1.0))]
    parts.append(disk(lambda p: (r[0] * np.cos(p), r[0] * np.sin(p)), z[0], nu, up=False,
                      uv_center=(0.5, 0.9), uv_radius=0.08))
    if open_top:
        wall = 0.05 * r.max()
        ri = np.maximum(r - wall, 1e-3)
        zi = z.copy()
        zi[0] = z[0] + wall
        rim_z = np.full(2, z[-1])
        parts.append(surf(rim_z, np.array([r[-1], ri[-1]]), (0.8, 0.82)))
        inner = surf(zi[::-1], ri[::-1], (0.82, 1.0))
        inner.faces = inner.faces[:, ::-1].copy()
        inner.normals = -inner.normals
        parts.append(inner)
        parts.append(disk(lambda p: (ri[0] * np.cos(p), ri[0] * np.sin(p)), zi[0], nu, up=True,
                          uv_center=(0.5, 0.9), uv_radius=0.08))
        if kind == "cup" and rng.random() < 0.7:
            parts.append(_handle(rng, r, z))
    else:
        parts.append(disk(lambda p: (r[-1] * np.cos(p), r[-1] * np.sin(p)), z[-1], nu, up=True,
                          uv_center=(0.5, 0.9), uv_radius=0.08))
    m = concatenate(parts, name=f"revolution_{kind}")
    return m


def _handle(rng, r, z) -> Mesh:
    """Half torus on the +x side of a cup."""
    h = z[-1] - z[0]
    R = rng.uniform(0.25, 0.35) * h
    rt = rng.uniform(0.04, 0.07) * h
    zc = z[0] + h * rng.uniform(0.45, 0.55)
    x0 = float(np.interp(zc, z, r)) - 0.3 * rt
    th = np.linspace(-np.pi / 2, np.pi / 2, 25)[:, None]
    ps = np.linspace(0, 2 * np.pi, 17)[None, :]
    cx = x0 + R * np.cos(th)
    cz = zc + R * np.sin(th)
    x = cx + rt * np.cos(ps) * np.cos(th)
    zz = cz + rt * np.cos(ps) * np.sin(th)
    y = rt * np.sin(ps) * np.ones_like(th)
    return grid_mesh(np.stack([x, y, zz], -1), v_range=(0.0, 0.1))


# ---------------------------------------------------------------- extrusion

def random_polygon(rng: np.random.Generator) -> np.ndarray:
    """(n,2) star-shaped polygon about the origin (counter-clockwise)."""
    kind = rng.choice(["regular", "star", "random", "rounded_rect"])
    if kind == "regular":
        n = int(rng.integers(3, 9))
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(0, np.pi)
        rad = np.ones(n)
    elif kind == "star":
        n = 2 * int(rng.integers(4, 8))
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
        rad = np.where(np.arange(n) % 2 == 0, 1.0, rng.uniform(0.4, 0.75))
    elif kind == "rounded_rect":
        a, b = 1.0, rng.uniform(0.3, 1.0)
        t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        p = rng.uniform(0.1, 0.4)
        return np.stack([a * _spow(np.cos(t), p), b * _spow(np.sin(t), p)], 1)
    else:
        n = int(rng.integers(5, 12))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = rng.uniform(0.5, 1.0, n)
    pts = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
    if rng.random() < 0.5:  # Chaikin smoothing
        for _ in range(int(rng.integers(1, 3))):
            q = np.roll(pts, -1, 0)
            pts = np.stack([0.75 * pts + 0.25 * q, 0.25 * pts + 0.75 * q], 1).reshape(-1, 2)
    return pts * np.array([1.0, rng.uniform(0.5, 1.0)])


def extrusion(rng: np.random.Generator, poly: np.ndarray | None = None) -> Mesh:
    poly = random_polygon(rng) if poly is None else np.asarray(poly, float)
    n = len(poly)
    h = rng.uniform(0.2, 2.0)
    taper = rng.uniform(0.6, 1.0) if rng.random() < 0.3 else 1.0
    top = poly * taper
    seg = np.linalg.norm(np.roll(poly, -1, 0) - poly, axis=1)
    per = np.concatenate([[0], np.cumsum(seg)]) / seg.sum()
    # sides: one quad per edge with its own vertices (hard edges)
    k = np.arange(n)
    kn = (k + 1) % n
    V = np.concatenate([np.c_[poly[k], np.zeros(n)], np.c_[poly[kn], np.zeros(n)],
                        np.c_[top[kn], np.full(n, h)], np.c_[top[k], np.full(n, h)]])
    uv = np.concatenate([np.c_[per[k], np.zeros(n)], np.c_[per[k + 1], np.zeros(n)],
                         np.c_[per[k + 1], np.full(n, 0.75)], np.c_[per[k], np.full(n, 0.75)]])
    a, b, c, d = k, k + n, k + 2 * n, k + 3 * n
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    e = poly[kn] - poly[k]
    fn = np.c_[e[:, 1], -e[:, 0], np.zeros(n)]
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    N = np.tile(fn, (4, 1))
    sides = Mesh(V, F, N, uv)
    caps = [disk(lambda p, q=poly: (q[:, 0], q[:, 1]), 0.0, n, up=False,
                 uv_center=(0.25, 0.875), uv_radius=0.12),
            disk(lambda p, q=top: (q[:, 0], q[:, 1]), h, n, up=True,
                 uv_center=(0.75, 0.875), uv_radius=0.12)]
    return concatenate([sides] + caps, name="extrusion")


# ---------------------------------------------------------------- primitive unions

def box(size, res: int = 1) -> Mesh:
    """Axis-aligned box centred at the origin, one uv chart per face (hard edges)."""
    sx, sy, sz = np.asarray(size, float) / 2
    faces = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u_ax, v_ax = [a for a in range(3) if a != axis]
            g = np.linspace(-1, 1, res + 1)
            U, Vv = np.meshgrid(g, g)
            P = np.zeros(U.shape + (3,))
            P[..., axis] = sign
            P[..., u_ax] = U * (sign if axis != 1 else -sign)
            P[..., v_ax] = Vv
            P = P * np.array([sx, sy, sz])
            m = grid_mesh(P)
            fn = np.zeros(3)
            fn[axis] = sign
            # orient faces outward
            v = m.vertices
            f = m.faces
            c = np.cross(v[f[0, 1]] - v[f[0, 0]], v[f[0, 2]] - v[f[0, 0]])
            if c @ fn < 0:
                m.faces = f[:, ::-1].copy()
            m.normals = np.tile(fn.astype(np.float32), (len(v), 1))
            faces.append(m)
    return concatenate(faces, name="box")


def cylinder(radius: float, height: float, nu: int = 32, cone_top: float = 1.0) -> Mesh:
    phi = np.linspace(0, 2 * np.pi, nu + 1)
    zz = np.linspace(-height / 2, height / 2, 4)
    rr = radius * np.linspace(1.0, cone_top, 4)
    P = np.stack([rr[:, None] * np.cos(phi), rr[:, None] * np.sin(phi),
                  np.repeat(zz[:, None], nu + 1, 1)], -1)
    parts = [grid_mesh(P, v_range=(0, 0.8)),
             disk(lambda p: (rr[0] * np.cos(p), rr[0] * np.sin(p)), zz[0], nu, up=False,
                  uv_center=(0.3, 0.9), uv_radius=0.08)]
    if rr[-1] > 1e-3:
        parts.append(disk(lambda p: (rr[-1] * np.cos(p), rr[-1] * np.sin(p)), zz[-1], nu,
                          up=True, uv_center=(0.7, 0.9), uv_radius=0.08))
    return concatenate(parts, name="cylinder")


def _transform(m: Mesh, R: np.ndarray, t: np.ndarray) -> Mesh:
    return m.copy_with(vertices=m.vertices @ R.T + t, normals=(m.normals @ R.T).astype(np.float32))


def primitive_union(rng: np.random.Generator, n_parts: int | None = None) -> Mesh:
    n_parts = int(rng.integers(2, 6)) if n_parts is None else n_parts
    parts = []
    for k in range(n_parts):
        s = 1.0 if k == 0 else rng.uniform(0.3, 0.8)
        kind = rng.choice(["sq", "box", "cyl", "cone"])
        if kind == "sq":
            m = superquadric(rng, axes=s * rng.uniform(0.25, 0.6, 3), res=(16, 32), deform=False)
        elif kind == "box":
            m = box(s * rng.uniform(0.3, 1.0, 3))
        elif kind == "cyl":
            m = cylinder(s * rng.uniform(0.15, 0.4), s * rng.uniform(0.4, 1.2))
        else:
            m = cylinder(s * rng.uniform(0.2, 0.4), s * rng.uniform(0.4, 1.0),
                         cone_top=rng.uniform(0.0, 0.5))
        R = np.eye(3) if k == 0 else (random_rotation(rng) if rng.random() < 0.6
                                      else np.eye(3))
        if k == 0:
            t = np.zeros(3)
        else:  # attach on the surface of the parts so far
            prev = np.concatenate([p.vertices for p in parts])
            t = prev[rng.integers(len(prev))] * rng.uniform(0.85, 1.0)
        parts.append(_transform(m, R, t))
    # each part gets its own horizontal band of the texture (distinct colours per part)
    for k, p in enumerate(parts):
        if p.uv is not None:
            p.uv = (p.uv * np.array([1.0, 1.0 / n_parts]) + np.array([0.0, k / n_parts])
                    ).astype(np.float32)
    m = concatenate(parts, name="union")
    m.colors = None
    return m


# ---------------------------------------------------------------- blobs and rings

def blob(rng: np.random.Generator, res=(32, 64)) -> Mesh:
    nv, nu = res
    eta = np.linspace(-np.pi / 2, np.pi / 2, nv + 1)[:, None]
    om = np.linspace(-np.pi, np.pi, nu + 1)[None, :]
    d = np.stack([np.cos(eta) * np.cos(om), np.cos(eta) * np.sin(om),
                  np.sin(eta) * np.ones_like(om)], -1)
    r = np.ones(d.shape[:2])
    for _ in range(int(rng.integers(3, 8))):
        w = rng.normal(size=3) * rng.uniform(0.8, 3.0)
        r += rng.uniform(0.03, 0.25) * np.sin(d @ w + rng.uniform(0, 2 * np.pi))
    r = np.maximum(r, 0.3)
    P = d * r[..., None] * rng.uniform(0.5, 1.0, 3)
    return grid_mesh(P, name="blob")


def torus(rng: np.random.Generator, res=(24, 64)) -> Mesh:
    R = 1.0
    r = rng.uniform(0.15, 0.5)
    p = rng.uniform(0.3, 1.0)
    nv, nu = res
    ps = np.linspace(-np.pi, np.pi, nv + 1)[:, None]
    th = np.linspace(0, 2 * np.pi, nu + 1)[None, :]
    rr = R + r * _spow(np.cos(ps), p)
    P = np.stack([rr * np.cos(th), rr * np.sin(th),
                  r * rng.uniform(0.5, 1.5) * _spow(np.sin(ps), p) * np.ones_like(th)], -1)
    return grid_mesh(P, name="torus")


FAMILIES = {
    "superquadric": superquadric,
    "union": primitive_union,
    "revolution": revolution,
    "extrusion": extrusion,
    "blob": blob,
    "torus": torus,
}
FAMILY_WEIGHTS = {"superquadric": 0.22, "union": 0.2, "revolution": 0.22, "extrusion": 0.16,
                  "blob": 0.12, "torus": 0.08}
