"""The results report: evaluation runs -> docs/results.md, figures, and the front page's table.

    python -m service.report                # runs every evaluation (about 20-30 min on 2 cores)
    python -m service.report --reuse        # rebuilds tables and figures from docs/eval/report

Each evaluation runs as its own `python -m service.evaluate` process, so the peak
memory it reports is that configuration's alone.  Nothing here is typed by
hand: every number in `docs/results.md` and in the block between the `results:begin` /
`results:end` markers of `--readme` is read from the JSON these runs write.
Figures need matplotlib (in the `train` extra).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .evaluate import markdown_table, stage_table

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
ESTIMATORS = ("nearest-view", "sift-pnp", "learned-cascade", "cascade")
OBJECT_NAMES = {1: "ape", 5: "can", 12: "holepuncher"}
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


# ------------------------------------------------------------------ running evaluations
def run_eval(name: str, argv: list[str], out: Path, reuse: bool, env: dict | None = None):
    """One `service.evaluate` process -> (summary rows, per-query records).  With `reuse`, a
    finished run's rows are read instead (its records too where they were kept)."""
    rows_p, recs_p = out / f"{name}.json", out / f"{name}.jsonl"
    if not (reuse and rows_p.is_file()):
        out.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "service.evaluate", *argv, "--quiet",
               "--json", str(rows_p), "--per-query", str(recs_p)]
        print("+", " ".join(cmd[1:]), flush=True)
        t0 = time.time()
        subprocess.run(cmd, check=True, cwd=ROOT, env={**os.environ, **(env or {})},
                       stdout=subprocess.DEVNULL)
        print(f"  {name}: {time.time() - t0:.0f} s", flush=True)
    rows = json.loads(rows_p.read_text())
    recs = ([json.loads(line) for line in recs_p.read_text().splitlines() if line.strip()]
            if recs_p.is_file() else [])
    return rows, recs


def parse_spec(spec: str) -> tuple[str, list[str]]:
    """'cascade:min_score=0' -> ('cascade', ['--option', 'min_score=0']); the whole spec
    is the row label."""
    name, _, opts = spec.partition(":")
    argv: list[str] = []
    for kv in filter(None, opts.split(";")):
        argv += ["--option", kv]
    return name, argv


def _slug(spec: str) -> str:
    return spec.replace(":", "_").replace("=", "-").replace(";", "_")


def plan(args) -> list[tuple[str, str, str, list[str]]]:
    """Every evaluation of the report: (section, label, run name, evaluate argv)."""
    lmo = ["bop", "--root", str(args.lmo), "--scene", "2", "--objects", "1,5,12"]
    jobs = []
    for spec in args.estimators:
        name, opts = parse_spec(spec)
        slug = _slug(spec)
        jobs.append(("main", spec, f"lmo_{slug}", [*lmo, "--estimator", name, *opts,
                                                   "--shots", "16,32", "--limit",
                                                   str(args.limit)]))
        if args.heldout:  # every query after the first `limit`: none was used to choose a setting
            jobs.append(("heldout", spec, f"heldout_lmo_{slug}", [
                *lmo, "--estimator", name, *opts, "--shots", "16,32", "--skip",
                str(args.limit)]))
        jobs.append(("dtu", spec, f"dtu_{slug}", ["dtu", "--root", str(args.dtu), "--shots",
                                                  "16", "--estimator", name, *opts]))
        if args.cape:
            jobs.append(("cape", spec, f"cape_{slug}", [
                "folder", "--root", str(args.cape), "--shots", "16,32", "--limit",
                str(args.cape_limit), "--estimator", name, *opts]))
    if args.ablation_estimator:
        name, opts = parse_spec(args.ablation_estimator)
        abl = [*lmo, "--estimator", name, *opts, "--shots", "32", "--limit",
               str(args.ablation_limit)]
        for k in (1, 3, 5):
            jobs.append(("ablation", f"K = {k}", f"abl_k{k}", [*abl, "--top-k", str(k)]))
        for st in (0, 1, 2):
            jobs.append(("ablation", f"stages = {st}", f"abl_stages{st}",
                         [*abl, "--top-k", "3", "--stages", str(st)]))
    return jobs


def run_all(args) -> dict:
    """The plan's evaluations, `args.jobs` processes at a time (finished ones are reused with
    `--reuse`), gathered by section."""
    from concurrent.futures import ThreadPoolExecutor

    jobs = plan(args)
    env = {"OMP_NUM_THREADS": "1"} if args.jobs > 1 else None
    # the longest runs first, so the pool ends together
    first = {"heldout": 0, "main": 1, "ablation": 2, "cape": 3, "dtu": 4}
    order = sorted(range(len(jobs)), key=lambda i: first[jobs[i][0]])
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        runs = pool.map(lambda i: run_eval(jobs[i][2], jobs[i][3], args.runs, args.reuse, env),
                        order)
        ran = dict(zip(order, runs, strict=True))
    done = [ran[i] for i in range(len(jobs))]
    res: dict = {"main": {}, "heldout": {}, "ablation": {}, "dtu": ([], []), "cape": ([], [])}
    for (section, label, _, _), (rows, recs) in zip(jobs, done, strict=True):
        if section != "ablation":
            for r in rows:
                r["estimator"] = label
        if section in ("dtu", "cape"):
            res[section][0].extend(rows)
            res[section][1].extend(recs)
        else:
            res[section][label] = (rows, recs)
    if "K = 3" in res["ablation"]:
        res["ablation"]["stages = 3"] = res["ablation"]["K = 3"]
    return res


# ------------------------------------------------------------------ tables
def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _mean(rows, key):
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(vals)) if vals else None


def main_table(main: dict) -> str:
    """Paper-style: one row per object (and the mean), ADD(S)-0.1d / Prj-5 per method and shots.
    The mean is over the objects (each object's rate counts once, whatever its query count)."""
    ests = list(main)
    head = ["object"] + [f"`{e}` {s}-shot" for s in (16, 32) for e in ests]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
             ]
    objs = sorted({r["object"] for rows, _ in main.values() for r in rows})

    def cell(est, shots, obj=None):
        rows = [r for r in main[est][0] if r["shots"] == shots and (obj is None or
                                                                    r["object"] == obj)]
        if not rows:
            return "-"
        return f"{_pct(_mean(rows, 'add01'))} / {_pct(_mean(rows, 'prj5'))}"

    for o in objs:
        lines.append("| " + " | ".join([f"{o} {OBJECT_NAMES.get(o, '')}".strip()] + [
            cell(e, s, o) for s in (16, 32) for e in ests]) + " |")
    lines.append("| **mean** | " + " | ".join(cell(e, s) for s in (16, 32) for e in ests) + " |")
    return "\n".join(lines)


def ablation_table(abl: dict, limit: int) -> str:
    head = ["setting", "n", "ADD(S)-0.1d %", "Prj-5 %", "rot med °", "ms/query",
            "peak RSS MB"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, (rows, recs) in abl.items():
        rot = float(np.median([r["rot_err_deg"] if r["rot_err_deg"] is not None else math.inf
                               for r in recs])) if recs else math.inf
        rss = max((r.get("peak_rss_mb") or 0.0) for r in rows)
        lines.append("| " + " | ".join([
            name, str(sum(r["n_queries"] for r in rows)), _pct(_mean(rows, "add01")),
            _pct(_mean(rows, "prj5")), f"{rot:.1f}", f"{_mean(rows, 'ms_per_query'):.0f}",
            f"{rss:.0f}" if rss else "-"]) + " |")
    return "\n".join(lines) + (f"\n\nLM-O objects 1, 5, 12 at 32 shots, first {limit} queries "
                               "per object; `K` candidates are refined and the best, "
                               "averaged with those that agree with it, kept; `stages = 0` "
                               "is the hypotheses unrefined, 1 after the PnP stage, 2 after "
                               "the 320-px featuremetric stage, 3 (the default) after the "
                               "640-px one; ms/query were measured with other jobs on the "
                               "2 cores (see the benchmark for speed).")


# ------------------------------------------------------------------ figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(fig, path: Path, title: str, fontsize: int = 10, dpi: int = 110) -> None:
    """Title, layout, write the PNG and free the figure (every report figure ends so)."""
    import matplotlib.pyplot as plt

    fig.suptitle(title, fontsize=fontsize)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def fig_stage_residuals(recs: list[dict], path: Path, label: str = "cascade") -> None:
    """Error before refinement and after each stage (the paper's averaged-residual figure)."""
    plt = _plt()
    n = max((len(r["stages"]) for r in recs), default=0)
    if n == 0:
        return
    labels = ["initial"] + [f"stage {s}" for s in range(1, n)]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, key, unit in ((axes[0], "rot_err_deg", "rotation error (°)"),
                          (axes[1], "proj", "projection error (px)")):
        data = [[r["stages"][s][key] for r in recs if len(r["stages"]) > s and
                 r["stages"][s][key] is not None] for s in range(n)]
        ax.boxplot(data, showfliers=False)
        ax.set_xticks(range(1, n + 1), labels)
        means = [float(np.mean(d)) if d else np.nan for d in data]
        ax.plot(range(1, n + 1), [float(np.median(d)) if d else np.nan for d in data],
                "o-", label="median")
        ax.plot(range(1, n + 1), means, "s--", label="mean")
        ax.set_ylabel(unit)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    _finish(fig, path, f"{label} on LM-O (32 shots): pose error per refinement stage")


def fig_threshold_curves(main: dict, diameters: dict[int, float], path: Path,
                         shots: int = 32) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    px = np.linspace(0, 40, 81)
    dd = np.linspace(0, 0.5, 51)
    for est, (_, recs) in main.items():
        rs = [r for r in recs if r["shots"] == shots]
        if not rs:
            continue
        proj = np.array([r["proj"] if r["proj"] is not None else np.inf for r in rs])
        add = np.array([(r["add"] if r["add"] is not None else np.inf) / diameters[r["object"]]
                        for r in rs])
        axes[0].plot(px, [(proj < t).mean() * 100 for t in px], label=est)
        axes[1].plot(dd, [(add < t).mean() * 100 for t in dd], label=est)
    axes[0].axvline(5, color="grey", lw=0.8, ls=":")
    axes[1].axvline(0.1, color="grey", lw=0.8, ls=":")
    axes[0].set(xlabel="projection threshold (px)", ylabel="queries within (%)")
    axes[1].set(xlabel="ADD(S) threshold (× diameter)", ylabel="queries within (%)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    _finish(fig, path, f"LM-O objects 1, 5, 12, {shots} shots")


def fig_qualitative(recs: list[dict], lmo: Path, path: Path, shots: int = 32,
                    per_object: int = 4, label: str = "cascade") -> None:
    """Query crops with the true box (green) and the estimate (blue): best, median, worst."""
    import cv2

    from .datasets import bop
    from .metrics import projected_box
    from .overlay import draw_overlay
    from .support import read_image

    plt = _plt()
    rs = [r for r in recs if r["shots"] == shots]
    objs = sorted({r["object"] for r in rs})
    fig, axes = plt.subplots(len(objs), per_object, figsize=(2.6 * per_object, 2.8 * len(objs)),
                             squeeze=False)
    for row, obj in enumerate(objs):
        o = bop.load_object(lmo, obj)
        lo, hi = o.points.min(0), o.points.max(0)
        anns = {f"{a.image_id:06d}_{a.inst}": a for a in bop.load_scene_annotations(lmo, 2, obj)}
        mine = sorted((r for r in rs if r["object"] == obj),
                      key=lambda r: r["proj"] if r["proj"] is not None else math.inf)
        picks = [mine[0], mine[min(1, len(mine) - 1)], mine[len(mine) // 2], mine[-1]]
        for col, r in enumerate(picks[:per_object]):
            a = anns[r["query"]]
            img = read_image(a.image_path)
            img = draw_overlay(img, a.K, np.array(r["pose_gt"]), (lo + hi) / 2, hi - lo,
                               axes=False, thickness=2)
            if r["pose"] is not None:
                img = draw_overlay(img, a.K, np.array(r["pose"]), (lo + hi) / 2, hi - lo,
                                   axes=False, box_colour=(40, 90, 255), thickness=2)
            crop = cv2.resize(_crop_around(img, a.bbox_obj, None if r["pose"] is None else
                                           projected_box(a.K, np.array(r["pose"]), o.points)),
                              (256, 256))
            ax = axes[row, col]
            ax.imshow(crop)
            ax.set_title(f"obj {obj} {r['query']}\nproj {r['proj']:.1f} px"
                         if r["proj"] is not None else f"obj {obj} {r['query']}\nno pose",
                         fontsize=7)
            ax.axis("off")
    _finish(fig, path, f"{label}, 32 shots: ground truth (green) and estimate (blue); "
            "best, second best, median, worst per object", fontsize=9, dpi=100)


def _crop_around(img: np.ndarray, box_gt, box_est) -> np.ndarray:
    """Square crop holding the true box and (when it is on screen) the estimated one."""
    h, w = img.shape[:2]
    boxes = [np.asarray(box_gt, float)]
    if box_est is not None and np.all(np.isfinite(box_est)):
        b = np.clip(np.asarray(box_est, float), [0, 0, 0, 0], [w, h, w, h])
        if b[2] > b[0] and b[3] > b[1]:
            boxes.append(b)
    b = np.stack(boxes)
    lo, hi = b[:, :2].min(0), b[:, 2:].max(0)
    c, half = (lo + hi) / 2, max(40.0, float((hi - lo).max()) * 0.6)
    x0, y0 = np.clip(c - half, 0, None).astype(int)
    x1, y1 = np.minimum(c + half, [w, h]).astype(int)
    return img[y0:y1, x0:x1]


# ------------------------------------------------------------------ documents
def machine() -> str:
    return (f"{os.cpu_count()} CPU cores ({platform.processor() or platform.machine()}), "
            f"Python {platform.python_version()}, no GPU")


def command_line(args) -> str:
    """The command that regenerates this report (options that differ from the defaults)."""
    parts = ["python -m service.report"]
    if list(args.estimators) != list(ESTIMATORS):
        parts.append(f'--estimators "{",".join(args.estimators)}"')
    for flag, value, default in (("--limit", args.limit, 50),
                                 ("--ablation-limit", args.ablation_limit, 20),
                                 ("--ablation-estimator", args.ablation_estimator, "cascade"),
                                 ("--figure-estimator", args.figure_estimator, "cascade")):
        if value != default:
            parts.append(f"{flag} {value}")
    if not args.heldout:
        parts.append("--no-heldout")
    return " ".join(parts)


def write_results(res: dict, args, minutes: float) -> tuple[str, str]:
    main = res["main"]
    all_rows = [r for rows, _ in main.values() for r in rows]
    cascade_rows = [r for spec, (rows, _) in main.items() if spec.startswith("cascade")
                    for r in rows]
    heldout_cascade = [r for spec, (rows, _) in res["heldout"].items()
                       if spec.startswith("cascade") for r in rows]
    summary = [
        "Main table (ADD(S)-0.1d % / Prj-5 %), LM-O scene 2, objects 1, 5, 12, first "
        f"{args.limit} queries per object:", "", main_table(main), "",
        "DTU scan 24 (16 support views, the rest queries; Prj-5 = reprojection of the "
        "extent box corners):", "", markdown_table(res["dtu"][0]),
    ]
    if res["cape"][0]:
        summary += ["", f"A capture of an object no shipped network was trained or tuned on "
                    f"(`{Path(args.cape).name}`, real photos with SfM poses; the first "
                    f"{args.cape_limit} queries after the farthest-point-sampled supports; "
                    "SfM units, so ADD uses the extent box's corners):", "",
                    markdown_table(res["cape"][0])]
    if res["heldout"]:
        n = {r["object"]: r["n_queries"] for rows, _ in res["heldout"].values() for r in rows
             if r["shots"] == 32}
        summary += ["", f"Held out: the same, on every query after the first {args.limit} per "
                    f"object ({', '.join(f'{n[o]}' for o in sorted(n))} queries of objects "
                    f"{', '.join(str(o) for o in sorted(n))} at 32 shots). Every setting "
                    f"chosen on LM-O was picked on the first {args.limit}; these queries "
                    f"played no part:", "",
                    main_table(res["heldout"])]
    if res["ablation"]:
        summary += ["", f"Ablation (`{args.ablation_estimator}`):", "",
                    ablation_table(res["ablation"], args.ablation_limit)]
    figs = ["![per-stage error](fig_stage_residuals.png)",
            "![threshold curves](fig_threshold_curves.png)",
            "![qualitative](fig_qualitative.png)"]
    cmd = command_line(args)
    doc = "\n".join([
        "# Results", "",
        f"Generated by `{cmd}` on {machine()} in {minutes:.0f} min "
        f"({time.strftime('%Y-%m-%d')}). Do not edit by hand; rerun the command.", "",
        *summary, "",
        "## All rows", "", markdown_table(all_rows), "",
        "## Per-stage errors of the cascade", "", stage_table(cascade_rows) or "(no cascade rows)",
        "", *(["## Per-stage errors of the cascade, held-out queries", "",
               stage_table(heldout_cascade), ""] if heldout_cascade else []),
        "## Figures", "", *figs, "",
    ])
    readme_block = "\n".join([
        BEGIN,
        f"Generated by `{cmd}` on {machine()} ({minutes:.0f} min); full tables and figures: "
        "[docs/results.md](docs/results.md).", "", *summary, "",
        "| per-stage error | threshold curves |", "|---|---|",
        "| ![](docs/fig_stage_residuals.png) | ![](docs/fig_threshold_curves.png) |", "",
        "Qualitative (green = ground truth, blue = estimate): "
        "[docs/fig_qualitative.png](docs/fig_qualitative.png)", END])
    return doc, readme_block


def update_readme(readme: Path, block: str) -> None:
    text = readme.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{readme} has no {BEGIN} ... {END} block to replace")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    readme.write_text(head + block + tail)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lmo", type=Path, default=SHARED / "lmo")
    ap.add_argument("--dtu", type=Path, default=SHARED / "dtu_scan24")
    ap.add_argument("--limit", type=int, default=50, help="LM-O queries per object")
    ap.add_argument("--ablation-limit", type=int, default=20)
    ap.add_argument("--cape", type=Path, default=SHARED / "captures" / "mold_gold_cape",
                    help="a posed capture folder evaluated with `folder` ('' to skip)")
    ap.add_argument("--cape-limit", type=int, default=40)
    ap.add_argument("--estimators", type=lambda s: s.split(","), default=list(ESTIMATORS),
                    help="comma-separated specs NAME[:KEY=VALUE;...] (options as in evaluate)")
    ap.add_argument("--ablation-estimator", default="cascade",
                    help="spec of the estimator ablated over K and stages ('' to skip)")
    ap.add_argument("--figure-estimator", default="cascade",
                    help="spec whose per-stage errors and qualitative grid are drawn")
    ap.add_argument("--jobs", type=int, default=1,
                    help="evaluations run at once (each single-threaded when > 1)")
    ap.add_argument("--runs", type=Path, default=ROOT / "docs" / "eval" / "report")
    ap.add_argument("--docs", type=Path, default=ROOT / "docs")
    ap.add_argument("--readme", type=Path, default=ROOT / "README.md")
    ap.add_argument("--reuse", action="store_true", help="read finished runs instead of rerunning")
    ap.add_argument("--no-heldout", dest="heldout", action="store_false",
                    help="skip the held-out table (LM-O queries after the first --limit)")
    ap.add_argument("--no-readme", action="store_true")
    args = ap.parse_args(argv)
    t0 = time.time()
    res = run_all(args)
    from .datasets import bop

    diam = {o: bop.load_object(args.lmo, o).diameter for o in (1, 5, 12)}
    args.docs.mkdir(parents=True, exist_ok=True)
    fig_spec = args.figure_estimator if args.figure_estimator in res["main"] else None
    if fig_spec:
        casc = [r for r in res["main"][fig_spec][1] if r["shots"] == 32]
        fig_stage_residuals(casc, args.docs / "fig_stage_residuals.png", fig_spec)
        fig_qualitative(res["main"][fig_spec][1], args.lmo, args.docs / "fig_qualitative.png",
                        label=fig_spec)
    fig_threshold_curves(res["main"], diam, args.docs / "fig_threshold_curves.png")
    minutes = (time.time() - t0) / 60
    meta = args.runs / "report_meta.json"
    if args.reuse and meta.is_file():
        minutes = json.loads(meta.read_text())["minutes"]
    else:
        meta.write_text(json.dumps({"minutes": round(minutes, 1), "machine": machine()}))
    doc, block = write_results(res, args, minutes)
    (args.docs / "results.md").write_text(doc)
    if not args.no_readme:
        update_readme(args.readme, block)
    print(f"wrote {args.docs / 'results.md'} ({minutes:.1f} min)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
