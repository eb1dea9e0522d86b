"""Camera effects: the unsharp mask by hand, and extra effects that stay off by default."""

from __future__ import annotations

import numpy as np

from model_export.synth.augment import EffectConfig, camera_effects, unsharp


def test_unsharp_by_hand():
    """A flat image is unchanged; a step edge overshoots by amount · (img − blur) on each side."""
    flat = np.full((9, 9, 3), 100, np.uint8)
    assert np.array_equal(unsharp(flat, 1.0, 0.8), flat)
    step = np.full((1, 40, 3), 50, np.uint8)
    step[:, 20:] = 150
    out = unsharp(step, 1.0, 1.0).astype(int)[0, :, 0]
    assert out[0] == 50 and out[-1] == 150  # far from the edge: unchanged
    # OpenCV's sigma-1 kernel on uint8: 7 taps exp(-k^2/2), k = -3..3; the first bright pixel
    # sees the taps k >= 0 of the step, so its blur is 50 + 100 * 0.6996 = 120 (rounded)
    g = np.exp(-np.arange(-3, 4) ** 2 / 2.0)
    blur = round(50 + 100 * g[3:].sum() / g.sum())
    assert blur == 120
    assert out[20] == 150 + (150 - blur) and out[19] == 50 - (150 - blur)


def test_sharpen_off_by_default_draws_nothing():
    """Defaults have no sharpening, and an inactive config leaves the image as it was."""
    assert EffectConfig().sharpen_prob == 0 and EffectConfig.mild().sharpen_prob == 0
    img = np.random.default_rng(0).integers(0, 255, (16, 16, 3), dtype=np.uint8)
    assert np.array_equal(camera_effects(np.random.default_rng(1), img, EffectConfig.none()), img)
