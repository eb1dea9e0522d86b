"""`python -m service.loadtest`, briefly, with the test estimator sleeping 0.25 s a query
(one thread and one waiting slot per replica): 2 replicas answer about twice as much as 1,
and at twice the sustainable rate the excess gets 503 + Retry-After, never another error."""

from __future__ import annotations

import json
import subprocess
import sys

from .conftest import FAKE_MODULE, LMO, REPO, clean_env


def test_loadtest_overload_answers_503_with_retry_after(tmp_path, postgres, lmo_ape):
    out = tmp_path / "load.json"
    r = subprocess.run(
        [sys.executable, "-m", "service.loadtest", "--estimator", "test-oracle",
         "--estimator-modules", FAKE_MODULE, "--query-options", '{"stages": 1}',
         "--data", str(LMO), "--threads", "1", "--queue-size", "1", "--duration", "1",
         "--max-requests", "40", "--store", postgres.create_database("cas6d_load"),
         "--json", str(out)], cwd=REPO, env=clean_env(PYTHONPATH=str(REPO)),
        capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    doc = json.loads(out.read_text())
    phases = {p["name"]: p for p in doc["phases"]}
    assert list(phases) == ["1 replica, sustainable", "1 replica, 2x sustainable",
                            "2 replicas, sustainable", "2 replicas, 2x sustainable"]
    for p in phases.values():
        assert p["failures"] == {} and set(p["statuses"]) <= {"200", "503"}, p
        if p["mode"] == "closed":
            assert p["statuses"].get("503", 0) == 0, p
        else:
            assert p["statuses"]["503"] > 0 and p["statuses"]["200"] > 0, p
    one = phases["1 replica, sustainable"]["throughput_rps"]
    two = phases["2 replicas, sustainable"]["throughput_rps"]
    assert 2.5 <= one <= 4.1 and two >= 1.5 * one, (one, two)
    assert "| 2 replicas, 2x sustainable |" in r.stdout
