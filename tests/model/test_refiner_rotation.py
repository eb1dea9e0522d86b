"""The shipped refiner turns poses the right way: on held-out synthetic objects, the true
pose turned about each camera axis is turned back by stage 1, in sign and in a good part of
the amount.  (`cpu-2`, before rotation matching, answered every such turn with the same
~2°: this test is what it failed, at 54 % right sign and gain 0.00.)"""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from model_export.diagnose import rotation_response  # noqa: E402
from model_export.estimator_torch import DEFAULT_CHECKPOINT  # noqa: E402
from model_export.nets import Cas6D  # noqa: E402

pytestmark = pytest.mark.slow
TURN = 0.25  # radians (14°), inside stage 1's ±30°
AGREE, GAIN = 0.75, 0.3  # share turned the right way; mean correction / turn


def test_stage_one_turns_rotation_back():
    torch.set_num_threads(2)
    model, _ = Cas6D.load(DEFAULT_CHECKPOINT)
    model.eval()
    r = rotation_response(model, stage=0, turn=TURN)
    print(r)
    assert r["n"] == 48
    assert r["max_target_error"] < 1e-6  # the target undoes exactly the turn applied
    assert r["sign_agreement"] >= AGREE, r
    assert r["gain"] >= GAIN, r
