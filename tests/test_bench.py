"""`service.bench` profiles: each runs, and the hybrid profile's nearest-view phases are
timed under `initialiser` (one LM-O query, shipped onnxruntime sessions; no timing is
asserted, the numbers belong to the benchmark)."""

from __future__ import annotations

import pytest

from service.bench import PROFILES, STAGES, _queries, time_estimator
from tests.shared_data import LMO, needs_lmo

pytestmark = [pytest.mark.slow, needs_lmo]


@pytest.fixture(scope="module")
def lmo():
    return _queries(LMO, 1, 16, 1)


@pytest.mark.parametrize("profile", ["hybrid", "fast"])
def test_profile_times_its_phases(lmo, profile):
    support, queries = lmo
    model, k, opts = PROFILES[profile]
    assert model == "shipped"
    row, _ = time_estimator("learned-cascade", support, queries, k, {"threads": 2, **opts}, 0)
    assert row["queries"] == 1 and row["k"] == k
    assert set(row["stages"]) == set(STAGES)
    st = {s: row["stages"][s]["p50_ms"] for s in STAGES}
    assert st["total"] > 0 and st["refiner"] > 0
    if profile == "hybrid":  # nearest-view proposes: no learned detector or search runs
        assert st["initialiser"] > 0 and st["detector"] == 0 and st["box_search"] == 0
    else:
        assert st["initialiser"] == 0 and st["detector"] > 0
