"""Numba z-buffer rasteriser kernels (CPU).

Two passes, both `njit(cache=True)` so the compile cost (a few seconds) is
paid once per machine:

* `raster_pass` scan-converts one object's triangles into shared buffers
  (depth, face id, instance id).  Vertex pixel positions and camera-space
  depths come from `service.geometry.transform_points` / `project`; pixel
  centres sit at integer coordinates, a pixel is covered when its centre is
  inside the triangle (edges inclusive).  Triangles with any vertex closer
  than `near` are dropped (scenes keep objects in front of the camera).
* `shade_pass` revisits the pixels an instance won and shades them:
  perspective-correct barycentrics (interpolating 1/z), bilinear texture
  lookup (uv, v = 0 at the texture's bottom row) times per-vertex colour,
  Lambert + Blinn-Phong specular from directional lights plus ambient,
  two-sided normals.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# no 'ninf'/'nnan': the depth buffer starts at +inf
_FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def raster_pass(pix, z, faces, inst, near, zbuf, fbuf, ibuf):  # pragma: no cover - jitted
    """Rasterise `faces` of one instance. pix (N,2) f8, z (N,) f8, faces (M,3) i4.

    zbuf (H,W) f4 (inf = empty), fbuf (H,W) i4, ibuf (H,W) i2; returns covered-pixel count.
    """
    H, W = zbuf.shape
    count = 0
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        z0, z1, z2 = z[i0], z[i1], z[i2]
        if z0 <= near or z1 <= near or z2 <= near:
            continue
        x0, y0 = pix[i0, 0], pix[i0, 1]
        x1, y1 = pix[i1, 0], pix[i1, 1]
        x2, y2 = pix[i2, 0], pix[i2, 1]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if abs(area) < 1e-12:
            continue
        xmin = max(int(np.ceil(min(x0, min(x1, x2)))), 0)
        xmax = min(int(np.floor(max(x0, max(x1, x2)))), W - 1)
        ymin = max(int(np.ceil(min(y0, min(y1, y2)))), 0)
        ymax = min(int(np.floor(max(y0, max(y1, y2)))), H - 1)
        if xmin > xmax or ymin > ymax:
            continue
        inv_area = 1.0 / area
        iz0, iz1, iz2 = 1.0 / z0, 1.0 / z1, 1.0 / z2
        eps = -1e-9
        for y in range(ymin, ymax + 1):
            for x in range(xmin, xmax + 1):
                w0 = ((x1 - x) * (y2 - y) - (x2 - x) * (y1 - y)) * inv_area
                w1 = ((x2 - x) * (y0 - y) - (x0 - x) * (y2 - y)) * inv_area
                w2 = 1.0 - w0 - w1
                if w0 < eps or w1 < eps or w2 < eps:
                    continue
                zz = 1.0 / (w0 * iz0 + w1 * iz1 + w2 * iz2)
                if zz < zbuf[y, x]:
                    if ibuf[y, x] != inst:
                        count += 1
                    zbuf[y, x] = zz
                    fbuf[y, x] = f
                    ibuf[y, x] = inst
    return count


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def shade_pass(pix, z, pcam, ncam, uv, colors, texture, has_tex, faces, inst, bbox,
               fbuf, ibuf, ambient, light_dirs, light_cols, specular, shininess,
               out):  # pragma: no cover - jitted
    """Shade the pixels of instance `inst` inside bbox (x0, y0, x1, y1) into out (H,W,3) f4."""
    Ht, Wt = texture.shape[0], texture.shape[1]
    nl = light_dirs.shape[0]
    for y in range(bbox[1], bbox[3] + 1):
        for x in range(bbox[0], bbox[2] + 1):
            if ibuf[y, x] != inst:
                continue
            f = fbuf[y, x]
            i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
            x0, y0 = pix[i0, 0], pix[i0, 1]
            x1, y1 = pix[i1, 0], pix[i1, 1]
            x2, y2 = pix[i2, 0], pix[i2, 1]
            area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
            w0 = ((x1 - x) * (y2 - y) - (x2 - x) * (y1 - y)) / area
            w1 = ((x2 - x) * (y0 - y) - (x0 - x) * (y2 - y)) / area
            w2 = 1.0 - w0 - w1
            # perspective-correct barycentrics
            a0, a1, a2 = w0 / z[i0], w1 / z[i1], w2 / z[i2]
            s = a0 + a1 + a2
            b0, b1, b2 = a0 / s, a1 / s, a2 / s
            # albedo
            cr = b0 * colors[i0, 0] + b1 * colors[i1, 0] + b2 * colors[i2, 0]
            cg = b0 * colors[i0, 1] + b1 * colors[i1, 1] + b2 * colors[i2, 1]
            cb = b0 * colors[i0, 2] + b1 * colors[i1, 2] + b2 * colors[i2, 2]
            if has_tex:
                u = b0 * uv[i0, 0] + b1 * uv[i1, 0] + b2 * uv[i2, 0]
                v = b0 * uv[i0, 1] + b1 * uv[i1, 1] + b2 * uv[i2, 1]
                tx = u * Wt - 0.5
                ty = (1.0 - v) * Ht - 0.5
                tx = min(max(tx, 0.0), Wt - 1.0)
                ty = min(max(ty, 0.0), Ht - 1.0)
                ix, iy = int(tx), int(ty)
                fx, fy = tx - ix, ty - iy
                jx, jy = min(ix + 1, Wt - 1), min(iy + 1, Ht - 1)
                w00, w01 = (1 - fx) * (1 - fy), fx * (1 - fy)
                w10, w11 = (1 - fx) * fy, fx * fy
                for c in range(3):
                    t = (w00 * texture[iy, ix, c] + w01 * texture[iy, jx, c]
                         + w10 * texture[jy, ix, c] + w11 * texture[jy, jx, c]) / 255.0
                    if c == 0:
                        cr *= t
                    elif c == 1:
                        cg *= t
                    else:
                        cb *= t
            # normal and view direction (camera at the origin)
            nx = b0 * ncam[i0, 0] + b1 * ncam[i1, 0] + b2 * ncam[i2, 0]
            ny = b0 * ncam[i0, 1] + b1 * ncam[i1, 1] + b2 * ncam[i2, 1]
            nz = b0 * ncam[i0, 2] + b1 * ncam[i1, 2] + b2 * ncam[i2, 2]
            nn = np.sqrt(nx * nx + ny * ny + nz * nz) + 1e-12
            nx, ny, nz = nx / nn, ny / nn, nz / nn
            px = b0 * pcam[i0, 0] + b1 * pcam[i1, 0] + b2 * pcam[i2, 0]
            py = b0 * pcam[i0, 1] + b1 * pcam[i1, 1] + b2 * pcam[i2, 1]
            pz = b0 * pcam[i0, 2] + b1 * pcam[i1, 2] + b2 * pcam[i2, 2]
            pn = np.sqrt(px * px + py * py + pz * pz) + 1e-12
            vx, vy, vz = -px / pn, -py / pn, -pz / pn
            if nx * vx + ny * vy + nz * vz < 0.0:
                nx, ny, nz = -nx, -ny, -nz
            dr, dg, db = ambient[0], ambient[1], ambient[2]
            sr, sg, sb = 0.0, 0.0, 0.0
            for k in range(nl):
                lx, ly, lz = light_dirs[k, 0], light_dirs[k, 1], light_dirs[k, 2]
                ndl = nx * lx + ny * ly + nz * lz
                if ndl <= 0.0:
                    continue
                dr += ndl * light_cols[k, 0]
                dg += ndl * light_cols[k, 1]
                db += ndl * light_cols[k, 2]
                if specular > 0.0:
                    hx, hy, hz = lx + vx, ly + vy, lz + vz
                    hn = np.sqrt(hx * hx + hy * hy + hz * hz) + 1e-12
                    ndh = (nx * hx + ny * hy + nz * hz) / hn
                    if ndh > 0.0:
                        sp = specular * ndh ** shininess
                        sr += sp * light_cols[k, 0]
                        sg += sp * light_cols[k, 1]
                        sb += sp * light_cols[k, 2]
            out[y, x, 0] = cr * dr + sr
            out[y, x, 1] = cg * dg + sg
            out[y, x, 2] = cb * db + sb


def warm_up() -> None:
    """Compile (or load from cache) both kernels on a tiny problem."""
    pix = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])
    z = np.ones(3)
    faces = np.array([[0, 1, 2]], np.int32)
    zb = np.full((4, 4), np.inf, np.float32)
    fb = np.full((4, 4), -1, np.int32)
    ib = np.full((4, 4), -1, np.int16)
    raster_pass(pix, z, faces, np.int16(0), 1e-3, zb, fb, ib)
    pc = np.ones((3, 3))
    nc = np.ones((3, 3), np.float32)
    shade_pass(pix, z, pc, nc, np.zeros((3, 2), np.float32), np.ones((3, 3), np.float32),
               np.zeros((1, 1, 3), np.uint8), False, faces, np.int16(0),
               np.array([0, 0, 3, 3], np.int64), fb, ib, np.ones(3), np.ones((1, 3)),
               np.ones((1, 3)), 0.1, 8.0, np.zeros((4, 4, 3), np.float32))
    out = np.zeros((4, 4, 3), np.uint8)
    composite_pass(np.zeros((4, 4, 3), np.float32), ib, out, np.array([0, 0, 3, 3], np.int64),
                   0.6, out)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def composite_pass(rgb, ids, bg, bbox, sigma, out):  # pragma: no cover - jitted
    """out (uint8) = background with the render blended in, edges anti-aliased.

    Alpha is the 3x3 Gaussian-blurred coverage; colour at edge pixels outside the mask is the
    coverage-weighted mean of the neighbouring rendered colours (no dark halo).
    """
    H, W = ids.shape
    k = np.empty(3)
    for d in range(3):
        if sigma > 0:
            k[d] = np.exp(-((d - 1) ** 2) / (2.0 * sigma * sigma))
        else:
            k[d] = 1.0 if d == 1 else 0.0
    ks = k[0] + k[1] + k[2]
    for d in range(3):
        k[d] /= ks
    for y in range(max(bbox[1] - 1, 0), min(bbox[3] + 2, H)):
        for x in range(max(bbox[0] - 1, 0), min(bbox[2] + 2, W)):
            a = 0.0
            cr = 0.0
            cg = 0.0
            cb = 0.0
            for dy in range(-1, 2):
                yy = min(max(y + dy, 0), H - 1)
                for dx in range(-1, 2):
                    xx = min(max(x + dx, 0), W - 1)
                    if ids[yy, xx] >= 0:
                        w = k[dy + 1] * k[dx + 1]
                        a += w
                        cr += w * rgb[yy, xx, 0]
                        cg += w * rgb[yy, xx, 1]
                        cb += w * rgb[yy, xx, 2]
            if a <= 0.0:
                continue
            if ids[y, x] >= 0:
                fr, fg, fb = rgb[y, x, 0], rgb[y, x, 1], rgb[y, x, 2]
            else:
                fr, fg, fb = cr / a, cg / a, cb / a
            for c in range(3):
                f = fr if c == 0 else (fg if c == 1 else fb)
                b = float(bg[y, x, c])
                v = b + (min(f, 1.0) * 255.0 - b) * a + 0.5
                out[y, x, c] = np.uint8(min(max(v, 0.0), 255.0))
