"""Dataset readers: PLY (hand-written files), BOP LM-O (ground truth vs boxes, support split)
and DTU (sphere centre vs masks)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from shared_data import DTU, LMO, needs_dtu, needs_lmo  # noqa: E402

from service import geometry as g
from service.datasets import bop, dtu
from service.datasets.ply import read_ply

# -- PLY ------------------------------------------------------------------------------------

VERTS = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1.25]], np.float32)
NORMALS = np.array([[0, 0, -1]] * 4 + [[0, 0, 1]], np.float32)
COLORS = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30], [200, 100, 50]], np.uint8)
UV = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]], np.float32)
TRIS = [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
QUAD = [0, 3, 2, 1]

_VPROPS = ("property float x\nproperty float y\nproperty float z\nproperty float nx\n"
           "property float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\n"
           "property uchar blue\nproperty uchar alpha\nproperty float texture_u\n"
           "property float texture_v\n")


def _header(fmt: str, faces) -> bytes:
    return (f"ply\nformat {fmt} 1.0\ncomment made by hand\ncomment TextureFile tex.png\n"
            f"element vertex {len(VERTS)}\n{_VPROPS}element face {len(faces)}\n"
            "property list uchar int vertex_indices\nend_header\n").encode()


def _write_ascii(path: Path, faces) -> Path:
    lines = [" ".join([*(f"{v:g}" for v in VERTS[i]), *(f"{v:g}" for v in NORMALS[i]),
                       *(str(c) for c in COLORS[i]), "255", *(f"{v:g}" for v in UV[i])])
             for i in range(len(VERTS))]
    lines += [" ".join(map(str, [len(f), *f])) for f in faces]
    path.write_bytes(_header("ascii", faces) + ("\n".join(lines) + "\n").encode())
    return path


def _write_binary(path: Path, faces) -> Path:
    vdt = np.dtype([("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 3), ("a", "u1"),
                    ("uv", "<f4", 2)])
    v = np.zeros(len(VERTS), vdt)
    v["p"], v["n"], v["c"], v["a"], v["uv"] = VERTS, NORMALS, COLORS, 255, UV
    body = v.tobytes() + b"".join(np.uint8(len(f)).tobytes() + np.asarray(f, "<i4").tobytes()
                                  for f in faces)
    path.write_bytes(_header("binary_little_endian", faces) + body)
    return path


def _check_mesh(mesh, faces_expected) -> None:
    assert np.allclose(mesh.vertices, VERTS) and mesh.vertices.shape == (5, 3)
    assert np.allclose(mesh.normals, NORMALS)
    assert mesh.colors.dtype == np.uint8 and np.array_equal(mesh.colors, COLORS)
    assert np.allclose(mesh.uv, UV)
    assert mesh.faces.dtype == np.int64 and np.array_equal(mesh.faces, faces_expected)
    assert mesh.texture_file == "tex.png"
    assert np.array_equal(mesh.elements["vertex"]["alpha"], [255] * 5)


@pytest.mark.parametrize("writer", [_write_ascii, _write_binary])
def test_ply_triangles(tmp_path, writer):
    _check_mesh(read_ply(writer(tmp_path / "m.ply", TRIS)), np.array(TRIS))


@pytest.mark.parametrize("writer", [_write_ascii, _write_binary])
def test_ply_mixed_polygons_are_fan_triangulated(tmp_path, writer):
    mesh = read_ply(writer(tmp_path / "m.ply", [QUAD, *TRIS]))
    _check_mesh(mesh, np.array([[0, 3, 2], [0, 2, 1], *TRIS]))


def test_ply_point_cloud_without_faces(tmp_path):
    p = tmp_path / "pc.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\n"
                 "property double z\nend_header\n1 2 3\n4 5 6\n")
    mesh = read_ply(p)
    assert np.array_equal(mesh.vertices, [[1, 2, 3], [4, 5, 6]]) and mesh.faces.shape == (0, 3)
    assert mesh.normals is None and mesh.colors is None and mesh.uv is None


def test_ply_rejects_non_ply(tmp_path):
    (tmp_path / "x.ply").write_text("solid cube\n")
    with pytest.raises(ValueError):
        read_ply(tmp_path / "x.ply")


@needs_lmo
@pytest.mark.parametrize("folder", ["models", "models_eval"])
def test_lmo_models_match_models_info(folder):
    info = bop.load_models_info(LMO)
    for obj_id in (1, 5, 12):
        mesh = read_ply(LMO / folder / f"obj_{obj_id:06d}.ply")
        assert len(mesh.vertices) > 1000 and mesh.faces.max() < len(mesh.vertices)
        lo = [info[obj_id][f"min_{a}"] for a in "xyz"]
        size = [info[obj_id][f"size_{a}"] for a in "xyz"]
        assert np.allclose(mesh.vertices.min(0), lo, atol=0.1)
        assert np.allclose(mesh.vertices.max(0) - mesh.vertices.min(0), size, atol=0.1)
        if folder == "models":
            assert mesh.colors.shape == mesh.vertices.shape and mesh.normals is not None


# -- BOP ------------------------------------------------------------------------------------


@needs_lmo
@pytest.mark.parametrize("obj_id,count", [(1, 187), (5, 199), (12, 200)])
def test_lmo_gt_projection_lands_in_bbox_obj(obj_id, count):
    obj = bop.load_object(LMO, obj_id)
    anns = bop.load_scene_annotations(LMO, 2, obj_id)
    assert len(anns) == count and all(a.obj_id == obj_id for a in anns)
    for a in anns:
        assert a.image_path.exists() and g.is_rotation(a.pose[:, :3], tol=1e-9)
        assert np.abs(a.pose - a.pose_raw).max() < 0.02
        uv = g.project_points(a.K, a.pose, obj.points)
        x0, y0, x1, y1 = a.bbox_obj + [-2, -2, 2, 2]
        inside = (uv[:, 0] >= x0) & (uv[:, 0] <= x1) & (uv[:, 1] >= y0) & (uv[:, 1] <= y1)
        assert inside.mean() >= 0.99, (a.image_id, inside.mean())
        # the box is tight: the projected extremes reach its edges
        lo, hi = uv.min(0), uv.max(0)
        assert np.all(np.abs(np.concatenate([lo, hi]) - a.bbox_obj) < 3.0), a.image_id


@needs_lmo
def test_lmo_annotation_fields():
    a = bop.load_scene_annotations(LMO, 2, 5)[0]
    assert a.image_id == 3 and a.inst == 1 and a.image_path.name == "000003.jpg"
    assert np.allclose(a.K, [[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])
    assert np.allclose(a.pose[:, 3], [134.36598053, 45.77287271, 964.78389285])
    assert np.allclose(a.bbox_obj, [376, 226, 436, 317]) and a.visib_fract == pytest.approx(0.9619,
                                                                                           abs=1e-4)
    obj = bop.load_object(LMO, 5)
    assert obj.diameter == pytest.approx(201.404) and not obj.symmetric
    assert np.allclose(obj.box_center, [0.0, 0.0, 0.0], atol=0.01)


@needs_lmo
@pytest.mark.parametrize("obj_id", [1, 5, 12])
def test_lmo_support_selection(obj_id):
    obj = bop.load_object(LMO, obj_id)
    anns = bop.load_scene_annotations(LMO, 2, obj_id)
    key = lambda a: (a.image_id, a.inst)  # noqa: E731
    sup32, q32 = bop.split_support_queries(anns, 32, obj.box_center)
    sup16, q16 = bop.split_support_queries(anns, 16, obj.box_center)
    for sup, q in ((sup16, q16), (sup32, q32)):
        assert all(a.visib_fract >= 0.7 for a in sup)
        assert len({key(a) for a in sup}) == len(sup)
        assert not {key(a) for a in sup} & {key(a) for a in q}
        assert len(sup) + len(q) == len(anns)
        assert [key(a) for a in q] == sorted(key(a) for a in q)
    assert [key(a) for a in sup16] == [key(a) for a in sup32[:16]]  # FPS prefix
    # spread: the FPS choice covers the viewpoints better than the first 16 eligible frames
    def spread(sel):
        c = g.camera_centers([a.pose for a in sel]) - obj.box_center
        d = np.linalg.norm(c[:, None] - c[None], axis=2)
        return d[~np.eye(len(sel), dtype=bool)].min()
    eligible = [a for a in anns if a.visib_fract >= 0.7]
    assert spread(sup16) > spread(eligible[:16])
    _, q_lim = bop.split_support_queries(anns, 16, obj.box_center, limit=5)
    assert [key(a) for a in q_lim] == [key(a) for a in q16[:5]]
    # held-out slice: the queries after the first 50, with the same supports
    sup_held, q_held = bop.split_support_queries(anns, 16, obj.box_center, skip=50, limit=5)
    assert [key(a) for a in sup_held] == [key(a) for a in sup16]
    assert [key(a) for a in q_held] == [key(a) for a in q16[50:55]]
    with pytest.raises(ValueError):
        bop.split_support_queries(anns, 16, obj.box_center, min_visib=1.01)
    with pytest.raises(ValueError, match="skip"):
        bop.split_support_queries(anns, 16, obj.box_center, skip=-1)


@needs_lmo
def test_lmo_support_set():
    task = bop.prepare_task(LMO, 2, 12, 16, limit=4)
    s = task.support
    info = bop.load_models_info(LMO)[12]
    size = np.array([info["size_x"], info["size_y"], info["size_z"]])
    assert len(s.views) == 16 and len(task.queries) == 4 and s.units == "mm"
    assert np.allclose(s.frame.center, [info[f"min_{a}"] for a in "xyz"] + size / 2)
    assert s.frame.diameter == pytest.approx(np.linalg.norm(size))
    assert np.allclose(s.frame.up, g.estimate_up([v.pose for v in s.views]))
    for v, a in zip(s.views, task.support_annotations, strict=True):
        assert v.image.shape == (480, 640, 3) and v.image.dtype == np.uint8
        assert np.allclose(v.pose, a.pose) and np.allclose(v.K, a.K)
    assert s.meta["image_ids"] == [a.image_id for a in task.support_annotations]
    # the manifest round-trips through JSON (what a user would upload)
    m = bop.support_manifest(task.obj, task.support_annotations)
    assert len(json.loads(m.model_dump_json())["views"]) == 16


# -- DTU ------------------------------------------------------------------------------------


@needs_dtu
def test_dtu_sphere_centre_projects_inside_every_mask():
    scene = dtu.load_scene(DTU)
    assert len(scene.views) == 49 and scene.radius > 0
    for v in scene.views:
        mask = v.read_mask()
        assert mask.shape == (600, 800)
        cam = g.transform_points(v.pose, scene.center[None])[0]
        assert cam[2] > scene.radius  # in front of the camera, outside the sphere
        u, w = np.round(g.project_points(v.K, v.pose, scene.center[None])[0]).astype(int)
        assert mask[w, u], v.index
        x0, y0, x1, y1 = v.mask_box()
        assert x0 <= u <= x1 and y0 <= w <= y1


@needs_dtu
def test_dtu_split_and_support_set():
    scene = dtu.load_scene(DTU)
    sup, q = dtu.split_support_queries(scene, 16)
    idx_s, idx_q = [v.index for v in sup], [v.index for v in q]
    assert len(set(idx_s)) == 16 and len(q) == 33 and not set(idx_s) & set(idx_q)
    assert [v.index for v in dtu.split_support_queries(scene, 8)[0]] == idx_s[:8]
    assert len(dtu.split_support_queries(scene, 16, limit=3)[1]) == 3
    s = dtu.build_support_set(scene, sup[:4])
    assert s.frame.diameter == pytest.approx(2 * scene.radius)  # box circumscribes the sphere
    assert np.allclose(s.frame.center, scene.center)
    assert s.views[0].image.shape == (600, 800, 3)
    corners = scene.corners()
    assert corners.shape == (8, 3)
    assert np.allclose(np.linalg.norm(corners - scene.center, axis=1), scene.radius)
