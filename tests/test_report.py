"""The report's tables come from evaluation rows (hand-made rows here), and it only ever
replaces the README between its markers."""

from __future__ import annotations

import pytest

from service import report


def _row(est, obj, shots, add01, prj5, **kw):
    return {"estimator": est, "object": obj, "shots": shots, "add01": add01, "prj5": prj5,
            "n_queries": 10, "ms_per_query": 100.0, "peak_rss_mb": 500.0, **kw}


def test_main_table_means_over_objects():
    main = {"nearest-view": ([_row("nearest-view", 1, 16, 0.1, 0.2),
                              _row("nearest-view", 5, 16, 0.3, 0.4)], []),
            "cascade": ([_row("cascade", 1, 16, 0.5, 0.5), _row("cascade", 5, 16, 0.0, 0.1)], [])}
    table = report.main_table(main)
    lines = table.splitlines()
    assert lines[0].startswith("| object | `nearest-view` 16-shot | `cascade` 16-shot")
    assert "| 1 ape | 10.0 / 20.0 | 50.0 / 50.0 |" in table
    assert lines[-1].startswith("| **mean** | 20.0 / 30.0 | 25.0 / 30.0 |")


def test_ablation_table_takes_the_median_over_queries():
    recs = [{"rot_err_deg": 10.0}, {"rot_err_deg": None}, {"rot_err_deg": 30.0}]
    abl = {"K = 1": ([_row("cascade", 1, 32, 0.2, 0.4)], recs)}
    table = report.ablation_table(abl, 20)
    assert "| K = 1 | 10 | 20.0 | 40.0 | 30.0 | 100 | 500 |" in table
    assert "first 20 queries" in table


def test_update_readme_replaces_only_the_block(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"head\n{report.BEGIN}\nold\n{report.END}\ntail\n")
    report.update_readme(readme, f"{report.BEGIN}\nnew\n{report.END}")
    assert readme.read_text() == f"head\n{report.BEGIN}\nnew\n{report.END}\ntail\n"
    (tmp_path / "bare.md").write_text("no markers")
    with pytest.raises(SystemExit, match="no"):
        report.update_readme(tmp_path / "bare.md", "x")


def test_heldout_runs_skip_the_tuning_queries(monkeypatch, tmp_path):
    """The held-out table evaluates every query after the first `--limit` (the ones LM-O
    settings were chosen on), with the same estimator options, and is printed."""
    calls = {}

    def fake_run_eval(name, argv, out, reuse, env=None):
        calls[name] = argv
        obj = [5, 12]
        return [_row("x", o, s, 0.1, 0.2, rot_err_median_deg=10.0, trans_err_median=5.0,
                     proj_median=4.0, iou50=0.9) for o in obj for s in (16, 32)], []

    monkeypatch.setattr(report, "run_eval", fake_run_eval)
    args = report.argparse.Namespace(
        runs=tmp_path, reuse=False, lmo=tmp_path, dtu=tmp_path, limit=50,
        estimators=["nearest-view", "cascade:min_score=0"], heldout=True,
        ablation_estimator="", ablation_limit=20, figure_estimator="cascade", jobs=1,
        cape=None, cape_limit=40)
    res = report.run_all(args)
    held = calls["heldout_lmo_cascade_min_score-0"]
    assert held[held.index("--skip") + 1] == "50" and "--limit" not in held
    assert held[held.index("--option") + 1] == "min_score=0"
    main = calls["lmo_cascade_min_score-0"]
    assert main[main.index("--limit") + 1] == "50" and "--skip" not in main
    _, block = report.write_results(res, args, 1.0)
    assert "every query after the first 50 per object (10, 10 queries of objects 5, 12" in block
    args.heldout = False
    assert report.run_all(args)["heldout"] == {}
    assert report.command_line(args).endswith("--no-heldout")
