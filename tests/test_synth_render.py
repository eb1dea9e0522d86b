"""Numba rasteriser against analytic cases and the geometry core's projection."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.synth.mesh import Material, Mesh
from model_export.synth.render import Instance, Lights, render, silhouette
from model_export.synth.shapes import box, superquadric
from service.geometry import look_at_pose, make_pose, project_points, quat_to_matrix

FLAT = Material(0.0, 1.0)


def _K(f, cx, cy, fy=None):
    return np.array([[f, 0, cx], [0, f if fy is None else fy, cy], [0, 0, 1.0]])


def _pose(t, R=None):
    return make_pose(np.eye(3) if R is None else R, t)


def _sphere(res=(64, 128)) -> Mesh:
    return superquadric(np.random.default_rng(0), axes=(1, 1, 1), e1=1.0, e2=1.0, res=res,
                        deform=False)


def _quad(x0, x1, y0, y1, z=0.0, uv=True, colors=None) -> Mesh:
    V = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    # u follows x; v = 1 at y0 (top of the image, y down) so textures appear upright
    UV = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], float) if uv else None
    N = np.tile([0.0, 0.0, -1.0], (4, 1))
    return Mesh(V, F, N, UV, colors, material=FLAT)


def test_sphere_silhouette_area():
    K = _K(200.0, 127.5, 130.0)
    d = 5.0
    mask = silhouette(K, (256, 256), Instance(_sphere(), _pose([0, 0, d])))
    r_px = 200.0 / np.sqrt(d * d - 1.0)  # tangent cone of a unit sphere
    assert mask.sum() == pytest.approx(np.pi * r_px ** 2, rel=0.01)
    ys, xs = np.nonzero(mask)
    assert xs.mean() == pytest.approx(127.5, abs=0.05)
    assert ys.mean() == pytest.approx(130.0, abs=0.05)


def test_cube_face_on_area_is_exact():
    # side 2 at front depth 4, f = 100: 50 px square whose edges fall between pixel centres
    K = _K(100.0, 100.5, 80.5)
    cube = box((2, 2, 2))
    r = render(K, (200, 160), [Instance(cube, _pose([0, 0, 5.0]))], shade=False)
    mask = r.ids == 0
    assert mask.sum() == 2500
    ys, xs = np.nonzero(mask)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (76, 125, 56, 105)
    assert np.allclose(r.depth[mask], 4.0, atol=1e-5)  # only the front face is seen


def test_depth_of_planes():
    K = _K(120.0, 64.0, 60.0)
    plane = _quad(-10, 10, -10, 10)
    r = render(K, (128, 120), [Instance(plane, _pose([0, 0, 3.0]))], shade=False)
    assert (r.ids == 0).all()
    assert np.allclose(r.depth, 3.0, atol=2e-6)
    # tilted plane: depth is the ray/plane intersection (perspective-correct 1/z)
    R = quat_to_matrix([np.cos(0.5), np.sin(0.5), 0.0, 0.0])  # 60° about x
    t = np.array([0.2, -0.1, 4.0])
    r = render(K, (128, 120), [Instance(_quad(-2, 2, -2, 2), _pose(t, R))], shade=False)
    n = R[:, 2]  # plane normal in the camera frame, passes through t
    ys, xs = np.mgrid[0:120, 0:128]
    rays = np.stack([(xs - 64.0) / 120, (ys - 60.0) / 120, np.ones_like(xs, float)], -1)
    z = (n @ t) / (rays @ n)
    m = r.ids == 0
    assert m.mean() > 0.1
    assert np.allclose(r.depth[m], z[m], rtol=1e-5)


def test_textured_quad_colors_and_perspective_uv():
    rng = np.random.default_rng(3)
    tex = rng.integers(0, 256, (8, 8, 3)).astype(np.uint8)
    q = _quad(-1, 1, -1, 1).copy_with(texture=tex)
    K = _K(64.0, 64.0, 64.0)  # quad at z=2 spans pixels 32..96, 8 px per texel
    r = render(K, (128, 128), [Instance(q, _pose([0, 0, 2.0]))], Lights.flat())
    for row in range(8):
        for col in range(8):
            px = r.rgb[36 + 8 * row, 36 + 8 * col]
            assert np.allclose(px, tex[row, col] / 255.0, atol=1e-5)
    # tilted quad with a horizontal ramp: u at a pixel is the ray/plane intersection's x
    ramp = np.tile(np.arange(256, dtype=np.uint8)[None, :, None], (4, 1, 3))
    q = _quad(-1, 1, -1, 1).copy_with(texture=ramp)
    R = quat_to_matrix([np.cos(0.6), 0.0, np.sin(0.6), 0.0])  # ~69° about y
    t = np.array([0.0, 0.0, 3.0])
    r = render(K, (128, 128), [Instance(q, _pose(t, R))], Lights.flat())
    m = r.ids == 0
    ys, xs = np.nonzero(m)
    rays = np.stack([(xs - 64.0) / 64, (ys - 64.0) / 64, np.ones(len(xs))], -1)
    n = R[:, 2]
    hit = rays * ((n @ t) / (rays @ n))[:, None]
    u = ((hit - t) @ R[:, 0] + 1) / 2
    inner = (u > 0.01) & (u < 0.99)
    expected = np.clip(u * 256 - 0.5, 0, 255) / 255
    assert np.abs(r.rgb[ys, xs, 0][inner] - expected[inner]).max() < 2e-3
    # affine (not perspective-correct) interpolation would be off by far more
    assert np.abs(expected[inner] - np.interp(xs[inner], [xs.min(), xs.max()], [0, 1])).max() \
        > 0.05


def test_vertex_colors_interpolate():
    V = np.array([[-1, -1, 0], [1, -1, 0], [0, 1, 0]], float)
    C = np.eye(3, dtype=np.float32)
    tri = Mesh(V, [[0, 1, 2]], np.tile([0, 0, -1.0], (3, 1)), colors=C, material=FLAT)
    K = _K(60.0, 64.0, 64.0)
    r = render(K, (128, 128), [Instance(tri, _pose([0, 0, 2.0]))], Lights.flat())
    # vertex pixels: (34, 34), (94, 34), (64, 94); centroid pixel (64, 54)
    assert np.allclose(r.rgb[54, 64], [1 / 3, 1 / 3, 1 / 3], atol=0.02)
    assert r.rgb[35, 36, 0] > 0.9 and r.rgb[35, 92, 1] > 0.9 and r.rgb[92, 64, 2] > 0.9


def test_lambert_and_ambient():
    white = _quad(-5, 5, -5, 5, colors=np.ones((4, 3), np.float32))
    K = _K(50.0, 32.0, 32.0)
    for angle in (0.0, np.pi / 3):
        light = Lights(np.full(3, 0.2), [[0.0, np.sin(angle), -np.cos(angle)]],
                       [[0.7, 0.7, 0.7]])
        r = render(K, (64, 64), [Instance(white, _pose([0, 0, 2.0]))], light)
        assert np.allclose(r.rgb[32, 32], 0.2 + 0.7 * np.cos(angle), atol=1e-5)
    # specular highlight adds light where the half vector meets the normal
    shiny = white.copy_with(material=Material(0.5, 20.0))
    light = Lights(np.zeros(3), [[0.0, 0.0, -1.0]], [[0.5, 0.5, 0.5]])
    r = render(K, (64, 64), [Instance(shiny, _pose([0, 0, 2.0]))], light)
    assert r.rgb[32, 32, 0] == pytest.approx(0.5 + 0.5 * 0.5, abs=1e-4)
    assert r.rgb[0, 0, 0] < r.rgb[32, 32, 0]


def test_occlusion_is_order_independent():
    K = _K(80.0, 64.0, 64.0)
    near = _quad(-1, 0.5, -1, 1, colors=np.tile([1.0, 0, 0], (4, 1)).astype(np.float32))
    far = _quad(-0.5, 1, -1, 1, colors=np.tile([0, 0, 1.0], (4, 1)).astype(np.float32))
    a = [Instance(near, _pose([0, 0, 3.0])), Instance(far, _pose([0, 0, 4.0]))]
    r1 = render(K, (128, 128), a, Lights.flat())
    r2 = render(K, (128, 128), a[::-1], Lights.flat())
    assert np.array_equal(r1.ids == 0, r2.ids == 1)
    assert np.allclose(r1.rgb, r2.rgb)
    assert r1.rgb[64, 64, 0] == 1.0 and r1.rgb[64, 64, 2] == 0.0  # overlap: the nearer quad


def test_rendered_vertex_markers_land_on_project_points():
    rng = np.random.default_rng(7)
    mesh = superquadric(rng, axes=(0.9, 0.6, 0.8), e1=0.7, e2=1.3, res=(16, 32), deform=False)
    K = _K(420.0, 150.3, 121.7, fy=433.0)
    pose = look_at_pose(np.array([2.5, -3.0, 1.6]), target=(0.1, -0.2, 0.05), up=(0, 0, 1))
    idx = []
    for i in rng.permutation(len(mesh.vertices)):  # well-separated vertices only
        if all(np.linalg.norm(mesh.vertices[i] - mesh.vertices[j]) > 0.15 for j in idx):
            idx.append(i)
        if len(idx) == 12:
            break
    marker = _sphere((12, 24))
    insts = [Instance(marker, make_pose(pose[:, :3], pose[:, :3] @ mesh.vertices[i] + pose[:, 3]),
                      0.02) for i in idx]
    r = render(K, (300, 250), insts, shade=False)
    expected = project_points(K, pose, mesh.vertices[idx])
    for k in range(len(idx)):
        ys, xs = np.nonzero(r.ids == k)
        assert len(xs) > 5
        assert np.hypot(xs.mean() - expected[k, 0], ys.mean() - expected[k, 1]) < 0.25
