"""Object splits: training and validation objects never overlap."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.synth.objects import (
    SPLITS_FILE,
    ObjectLibrary,
    load_splits,
    mesh_ids,
    split_objects,
)


def test_split_file_is_disjoint_and_complete():
    s = load_splits(SPLITS_FILE)
    train, val = split_objects("train"), split_objects("val")
    assert not set(train["meshes"]) & set(val["meshes"])
    (a0, a1), (b0, b1) = train["procedural"], val["procedural"]
    assert a0 < a1 and b0 < b1 and (a1 <= b0 or b1 <= a0)
    assert not set(train["backgrounds"]) & set(val["backgrounds"])
    for ds in ("hope", "ycb"):
        on_disk = set(mesh_ids(ds))
        if not on_disk:
            pytest.skip("shared/assets/meshes not present")
        listed = [m for m in train["meshes"] + val["meshes"] if m.startswith(ds + ":")]
        assert len(listed) == len(set(listed))
        assert set(listed) == on_disk  # every asset mesh is in exactly one split
    # evaluation objects (LM-O) are in neither split
    assert "lmo" in s["excluded"]
    assert not any(m.startswith("lmo") for m in train["meshes"] + val["meshes"])


def test_library_stays_in_its_split():
    lib = ObjectLibrary("val")
    rng = np.random.default_rng(0)
    ids = {lib.sample_id(rng) for _ in range(200)}
    val = split_objects("val")
    lo, hi = val["procedural"]
    for i in ids:
        if i.startswith("proc:"):
            assert lo <= int(i[5:]) < hi
        else:
            assert i in val["meshes"]
    with pytest.raises(ValueError):
        lib.get("proc:5")  # a training seed
    with pytest.raises(ValueError):
        lib.get(split_objects("train")["meshes"][0])
    assert all(f.name.startswith("bsds_val_") for f in lib.photos.files)
