"""Is the default estimator's score a confidence?  Scores on photos with and without the object.

    python -m service.evaluate bop --estimator cascade --shots 32 --limit 50 \
        --option min_score=0 --per-query /tmp/dev32.jsonl
    python -m model_export.diagnose_confidence --positives /tmp/dev32.jsonl \
        --json docs/eval/features/confidence.json

Positives: the per-query records of an evaluation run (LM-O objects 1, 5, 12, first 50
queries, 32 shots, run with `min_score=0` so every pose is kept), split into correct poses
(Prj-5) and wrong ones.  Negatives, with the same support sets and the same estimator:

- `masked`: LM-O query photos with the object's true projected extent box (widened by 15 %)
  painted grey, so the object is gone and the rest of the scene is as it was;
- `background`: photos of other scenes (`../shared/assets/backgrounds`, resized to 640x480,
  the query's intrinsics);
- `dtu`: DTU scan 24 photos (resized to 640x480 with their intrinsics scaled).

For every threshold (0 to 0.95 in steps of 0.05) the table gives the share of correct
poses kept and of negatives refused; the chosen default is the highest one that keeps
`--keep` of the correct poses.  Only LM-O's ground truth is read (to paint the box and to
label positives); nothing is trained.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from service.datasets import bop, dtu
from service.estimators import EstimatorOptions, build_estimator
from service.evaluate import _option, bop_queries
from service.geometry import project_points
from service.support import read_image

SHARED = Path(__file__).resolve().parents[2] / "shared"


def masked(image: np.ndarray, K: np.ndarray, pose: np.ndarray, corners: np.ndarray,
           grow: float = 0.15) -> np.ndarray:
    """The photo with the projected box of `corners` under `pose` (widened) painted grey."""
    uv = project_points(K, pose, corners)
    lo, hi = uv.min(0), uv.max(0)
    pad = grow * (hi - lo) / 2
    (x0, y0), (x1, y1) = np.floor(lo - pad).astype(int), np.ceil(hi + pad).astype(int)
    out = image.copy()
    out[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = 128
    return out


def negatives(n: int, seed: int):
    """(kind, image, K or None) negatives from backgrounds and DTU (K None: the query's)."""
    rng = np.random.default_rng(seed)
    bgs = sorted((SHARED / "assets" / "backgrounds").glob("*.jpg"))
    for p in rng.choice(bgs, size=min(n, len(bgs)), replace=False):
        img = cv2.resize(read_image(p), (640, 480), interpolation=cv2.INTER_AREA)
        yield "background", img, None
    scene = dtu.load(SHARED / "data" / "dtu_scan24")
    for i in rng.choice(len(scene.views), size=min(n, len(scene.views)), replace=False):
        v = scene.views[int(i)]
        img = v.read_image()
        h, w = img.shape[:2]
        K = np.diag([640 / w, 480 / h, 1.0]) @ np.asarray(v.K, float)
        yield "dtu", cv2.resize(img, (640, 480), interpolation=cv2.INTER_AREA), K


def run(positives: Path, estimator: str, shots: int, n_neg: int, seed: int,
        options: dict | None = None) -> dict:
    recs = [json.loads(line) for line in positives.read_text().splitlines() if line.strip()]
    scores: dict[str, list[float]] = {"correct": [], "wrong": [], "masked": [],
                                      "background": [], "dtu": []}
    for r in recs:
        if r.get("score") is not None:
            scores["correct" if r["prj5"] else "wrong"].append(float(r["score"]))
    for obj in sorted({int(r["object"]) for r in recs}):
        task = bop.prepare_task(SHARED / "data" / "lmo", 2, obj, shots, limit=n_neg)
        queries, _ = bop_queries(task)
        est = build_estimator(estimator, task.support, EstimatorOptions(
            extra={**(options or {}), "min_score": 0.0}))
        corners = task.support.frame.corners
        for q in queries:
            img = masked(read_image(q.image_path), q.K, q.pose_gt, corners)
            scores["masked"].append(float(est.estimate(img, q.K).score))
        for kind, img, K in negatives(n_neg, seed + obj):
            scores[kind].append(float(est.estimate(img, queries[0].K if K is None else K)
                                      .score))
    return scores


def table(scores: dict[str, list[float]], keep: float) -> tuple[str, float]:
    ts = np.round(np.arange(0.0, 0.96, 0.05), 2)
    lines = ["| threshold | correct kept % | wrong refused % | masked refused % | "
             "background refused % | DTU refused % |", "|---|---|---|---|---|---|"]
    for t in ts:
        c = [np.mean(np.asarray(scores[k]) >= t) * 100 for k in ("correct",)]
        r = [np.mean(np.asarray(scores[k]) < t) * 100 for k in ("wrong", "masked",
                                                                 "background", "dtu")]
        lines.append(f"| {t:.2f} | " + " | ".join(f"{v:.1f}" for v in [*c, *r]) + " |")
    kept = [t for t in ts if np.mean(np.asarray(scores["correct"]) >= t) >= keep]
    return "\n".join(lines), float(max(kept))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--positives", type=Path, required=True,
                    help="per-query JSONL of an evaluation run with min_score=0")
    ap.add_argument("--estimator", default="cascade")
    ap.add_argument("--shots", type=int, default=32)
    ap.add_argument("--negatives", type=int, default=20, help="per kind and object")
    ap.add_argument("--keep", type=float, default=0.95,
                    help="share of the correct poses the chosen threshold keeps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--option", type=_option, action="append", default=[],
                    help="KEY=VALUE estimator option, as for the evaluation run (repeatable)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    scores = run(args.positives, args.estimator, args.shots, args.negatives, args.seed,
                 dict(args.option))
    text, chosen = table(scores, args.keep)
    print(text)
    print(f"\nthreshold keeping {args.keep:.0%} of the correct poses: {chosen:.2f}")
    if args.json:
        args.json.write_text(json.dumps({"scores": scores, "keep": args.keep,
                                         "threshold": chosen, "table": text}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
