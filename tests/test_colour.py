"""The object colour model (`service.colour`) against hand-built photos."""

from __future__ import annotations

import numpy as np

from service.colour import LEVELS, backproject, colour_map, colour_model, quantise
from service.geometry import crop_intrinsics, look_at_pose

RED, BLUE, GREEN = (230, 20, 20), (20, 20, 230), (20, 230, 20)


def _photo(size: int = 200):
    """A camera 5 radii from the unit object sphere, looking at it: the sphere is a red
    disk at the image centre, the rest of the photo is blue."""
    K = crop_intrinsics(400.0, size)
    pose = look_at_pose(np.array([0.0, 0.0, -5.0]), np.zeros(3), np.array([0.0, -1.0, 0.0]))
    yy, xx = np.indices((size, size))
    r = 400.0 / 5.0  # sphere radius in pixels (focal / distance)
    img = np.empty((size, size, 3), np.uint8)
    img[:] = BLUE
    img[np.hypot(xx - (size - 1) / 2, yy - (size - 1) / 2) < 0.9 * r] = RED
    return img, K, pose


def test_quantise_hand_computed():
    img = np.array([[[0, 0, 0], [255, 255, 255], [16, 32, 255]]], np.uint8)
    assert quantise(img).tolist() == [[0, LEVELS**3 - 1, (1 * LEVELS + 2) * LEVELS + 15]]


def test_object_colours_score_high_and_surroundings_low():
    img, K, pose = _photo()
    table = colour_model([img, img[:, ::-1].copy()], [K, K], [pose, pose])
    assert table.dtype == np.float32 and table.shape == (LEVELS**3,)
    red, blue, green = (int(quantise(np.array([[c]], np.uint8))[0, 0]) for c in (RED, BLUE, GREEN))
    # red is only inside the disk and blue only outside: both ratios hit the clip
    assert table[red] == 1.0 and table[blue] == -1.0
    # never seen: only the add-one counts, so every unseen colour gets the same ratio,
    # log(background total / object total) / 3, between the two
    seen = {red, blue}
    unseen = np.array([i for i in range(LEVELS**3) if i not in seen])
    assert np.ptp(table[unseen]) == 0.0 and -1.0 < table[green] < 1.0
    assert np.all(np.abs(table) <= 1.0)


def test_colour_map_averages_each_stride_cell():
    img, K, pose = _photo()
    table = colour_model([img], [K], [pose])
    query = np.empty((16, 24, 3), np.uint8)
    query[:] = BLUE
    query[:, :8] = RED  # first cell column red
    query[:2, 8:16] = RED  # a quarter of the middle column's upper cell
    m = colour_map(table, query)
    assert m.shape == (2, 3)
    np.testing.assert_allclose(m, [[1.0, -0.5, -1.0], [1.0, -1.0, -1.0]], atol=1e-6)
    np.testing.assert_array_equal(backproject(table, query)[0, :8], 1.0)
