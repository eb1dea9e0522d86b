"""Mesh loaders (HOPE PLY, YCB OBJ, vertex-coloured PLY) and procedural objects."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model_export.synth.loaders import load_obj, load_ply, write_ply
from model_export.synth.mesh import Mesh, normalise
from model_export.synth.objects import MESH_DIR, load_mesh_object, procedural_object
from model_export.synth.shapes import FAMILIES

HOPE = MESH_DIR / "hope"
YCB = MESH_DIR / "ycb"
needs_assets = pytest.mark.skipif(not (HOPE / "obj_000001.ply").exists(),
                                  reason="shared/assets/meshes not present")


@needs_assets
def test_hope_ply_textured_and_normalised():
    m = load_ply(HOPE / "obj_000001.ply", units="mm")
    assert (len(m.vertices), len(m.faces)) == (16480, 27720)
    assert m.textured and m.texture.shape == (1024, 1024, 3)
    assert m.uv.min() >= 0 and m.uv.max() <= 1
    info = json.loads((HOPE / "models_info.json").read_text())["1"]
    size = np.array([info["size_x"], info["size_y"], info["size_z"]])
    assert np.allclose(m.vertices.max(0) - m.vertices.min(0), size, atol=0.01)
    obj = load_mesh_object("hope:obj_000001")
    v = obj.mesh.vertices
    assert np.abs(v).max() <= 1.0 + 1e-9
    assert np.allclose((v.max(0) + v.min(0)) / 2, 0, atol=1e-9)
    # the frame is the service's ObjectFrame.from_box of the model's box (models_info at eval)
    assert obj.frame.diameter == pytest.approx(np.linalg.norm(size), abs=0.02)
    assert np.allclose(obj.frame.center, [info["min_x"] + size[0] / 2, info["min_y"]
                                          + size[1] / 2, info["min_z"] + size[2] / 2], atol=0.01)
    assert np.allclose(obj.up, [0, 0, 1]) and obj.mesh.units == "mm"
    assert np.allclose(obj.frame.denormalise_points(v), m.vertices)


@needs_assets
def test_ycb_obj_atlas_in_metres():
    m = load_obj(YCB / "011_banana" / "textured.obj", units="m")
    assert len(m.faces) == 16384
    assert m.textured and m.normals is not None
    assert m.faces.max() < len(m.vertices)
    ext = m.vertices.max(0) - m.vertices.min(0)
    assert ext.min() > 0.03 and ext.max() < 0.25  # metres
    obj = load_mesh_object("ycb:011_banana")
    assert obj.frame.diameter == pytest.approx(np.linalg.norm(ext))
    assert np.abs(obj.mesh.vertices).max() <= 1.0 + 1e-9


def test_obj_with_polygons_negative_indices_and_kd(tmp_path):
    (tmp_path / "m.mtl").write_text("newmtl red\nKd 1 0 0\n")
    (tmp_path / "m.obj").write_text(
        "mtllib m.mtl\nusemtl red\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\n"
        "f 1//1 2//1 3//1 4//1\nf -4//-1 -2//-1 -1//-1\n")
    m = load_obj(tmp_path / "m.obj")
    assert len(m.faces) == 3 and m.uv is None
    assert np.allclose(m.colors, [1, 0, 0])


@pytest.mark.parametrize("binary", [True, False])
def test_vertex_colored_ply_round_trip(tmp_path, binary):
    rng = np.random.default_rng(0)
    V = rng.normal(size=(30, 3))
    F = rng.integers(0, 30, (40, 3))
    C = rng.integers(0, 256, (30, 3)) / 255.0
    m = Mesh(V, F, colors=C)
    p = write_ply(tmp_path / "m.ply", m, binary=binary)
    r = load_ply(p)
    assert np.allclose(r.vertices, V, atol=1e-5) and np.array_equal(r.faces, F)
    assert np.allclose(r.colors, C, atol=1e-6) and r.texture is None
    assert np.allclose(r.normals, m.normals, atol=1e-5)


def test_ascii_ply_quads_and_alpha(tmp_path):
    (tmp_path / "q.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
        "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
        "property uchar alpha\nelement face 1\nproperty list uchar int vertex_indices\n"
        "end_header\n0 0 0 255 0 0 255\n1 0 0 0 255 0 255\n1 1 0 0 0 255 255\n"
        "0 1 0 255 255 255 255\n4 0 1 2 3\n")
    m = load_ply(tmp_path / "q.ply")
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    assert np.allclose(m.colors[1], [0, 1, 0])


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_procedural_families_valid_and_deterministic(family):
    a = procedural_object(11, family=family)
    b = procedural_object(11, family=family)
    m = a.mesh
    assert np.array_equal(m.vertices, b.mesh.vertices)
    assert (m.texture is None) == (b.mesh.texture is None)
    if m.texture is not None:
        assert np.array_equal(m.texture, b.mesh.texture)
    assert np.isfinite(m.vertices).all() and np.isfinite(m.normals).all()
    assert m.faces.min() >= 0 and m.faces.max() < len(m.vertices)
    assert np.abs(m.vertices).max() <= 1.0 + 1e-9  # unit sphere
    assert np.allclose(np.linalg.norm(m.normals, axis=1), 1, atol=1e-4)
    assert a.frame.diameter > 0 and np.allclose(a.up, [0, 0, 1])
    assert m.textured or m.colors is not None


def test_procedural_variety_and_plain_share():
    objs = [procedural_object(s) for s in range(60)]
    families = {o.meta["family"] for o in objs}
    styles = [o.meta["style"] for o in objs]
    assert len(families) >= 5
    plain = sum(s in ("plain", "plain_label", "vertex_color") for s in styles)
    assert plain >= 0.25 * len(objs)
    assert {"noise", "stripes", "checkers"} & set(styles)
    assert procedural_object(1).mesh.vertices.shape != procedural_object(2).mesh.vertices.shape \
        or not np.allclose(procedural_object(1).mesh.vertices, procedural_object(2).mesh.vertices)


def test_normalise_uses_box_frame():
    V = np.array([[0, 0, 0], [4, 0, 0], [0, 2, 0], [0, 0, 6.0]])
    m = normalise(Mesh(V, [[0, 1, 2], [0, 2, 3]]))
    assert np.allclose(m.frame.center, [2, 1, 3])
    assert m.frame.diameter == pytest.approx(np.sqrt(16 + 4 + 36))
    assert np.allclose(m.vertices, (V - [2, 1, 3]) / (np.sqrt(56) / 2))
