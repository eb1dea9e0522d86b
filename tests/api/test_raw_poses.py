"""A support set with BOP LM-O's raw ground-truth rotations, as stored in scene_gt.json, over
HTTP: they deviate from rotations by up to ~0.014 (the can, object 5), are accepted, used as
the nearest rotations and reported on the object; a rotation further off is refused with
its deviation, naming the view."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.support import POSE_EXACT, POSE_TOLERANCE, rotation_deviation
from tests.shared_data import LMO, needs_lmo

from .helpers import assert_problem

pytestmark = needs_lmo


@pytest.fixture(scope="module")
def can_raw():
    """Object 5's support split (16 views) with frame 982 among them, every pose raw."""
    from service.datasets import bop

    obj = bop.load_object(LMO, 5)
    anns = bop.load_scene_annotations(LMO, 2, 5)
    support, _ = bop.split_support_queries(anns, 16, obj.box_center)
    if all(a.image_id != 982 for a in support):
        support = [*support[:-1], next(a for a in anns if a.image_id == 982)]
    manifest = bop.support_manifest(obj, support, "lmo-can-raw").model_dump(
        mode="json", exclude_none=True)
    for view, a in zip(manifest["views"], support, strict=True):
        view["pose"] = a.pose_raw.tolist()
    images = {a.name: a.image_path.read_bytes() for a in support}
    return manifest, images, support


def _parts(manifest, images):
    return ({"manifest": json.dumps(manifest)},
            [("images", (n, b, "image/jpeg")) for n, b in images.items()])


def test_raw_lmo_poses_upload_and_are_reported(real, can_raw):
    manifest, images, support = can_raw
    dev = [rotation_deviation(a.pose_raw[:, :3]) for a in support]
    assert 5e-3 < max(dev) < POSE_TOLERANCE  # off by more than the old 1e-3 refused
    r = real.post("/objects", data=_parts(manifest, images)[0],
                  files=_parts(manifest, images)[1], params={"replace": "true"})
    assert r.status_code in (200, 201), r.text
    got = real.get("/objects/lmo-can-raw").json()
    i982 = next(i for i, a in enumerate(support) if a.image_id == 982)
    assert i982 in got["pose_projected_views"]
    assert got["pose_projected_views"] == [i for i, d in enumerate(dev) if d > POSE_EXACT]
    assert got["max_pose_deviation"] == pytest.approx(max(dev), rel=1e-9)
    assert real.delete("/objects/lmo-can-raw").status_code == 204


def test_a_rotation_beyond_the_tolerance_is_refused_with_its_deviation(real, can_raw):
    manifest, images, _ = can_raw
    bad = json.loads(json.dumps(manifest))
    pose = np.asarray(bad["views"][3]["pose"], float)
    pose[:, :3] *= 1.03  # a scaled rotation: det R ~ 1.09
    bad["views"][3]["pose"] = pose.tolist()
    data, files = _parts(bad, images)
    body = assert_problem(real.post("/objects", data=data, files=files), 422,
                          "manifest.views[3].pose")
    assert f"deviates by {rotation_deviation(pose[:, :3]):.3g}" in json.dumps(body)
    assert real.get("/objects/lmo-can-raw").status_code == 404
