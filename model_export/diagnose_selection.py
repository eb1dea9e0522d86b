"""Which of the K refined candidates should answer?  Selection scores and consensus.

    python -m model_export.diagnose_selection --shots 32 --json docs/eval/features/selection_32.json

Runs the default `cascade` (`min_score` 0, consensus off, so every refined candidate
and its own pose are returned) on the first `--limit` LM-O queries of objects 1, 5, 12
and, for every candidate, reads other scores at its pose besides the verification
score the cascade ranks by: the share of verified points at other cosine floors, the
count instead of the share, the mean cosine, the same on a 640-px crop, and the number
of query keypoints matched within 3 / 6 / 12 crop px of their point's projection.
It then tabulates ADD(S)-0.1d and Prj-5 when each score picks the answer, when a perfect
picker does (the oracle), and when the best candidate is averaged with those within
0-20° (and 10 % depth) of it (`cascade.consensus`).  Ground truth only labels the
candidates; nothing is trained.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from service import metrics
from service.datasets import bop
from service.estimators import EstimatorOptions, build_estimator
from service.estimators.cascade import consensus
from service.evaluate import bop_queries
from service.features.sparse_model import match_to_model
from service.geometry import project_points
from service.support import read_image

SHARED = Path(__file__).resolve().parents[2] / "shared"
CONSENSUS_DEG = (0.0, 5.0, 10.0, 15.0, 20.0)


def candidate_scores(est, image: np.ndarray, K: np.ndarray, pose_n: np.ndarray) -> dict:
    """Alternative scores of one candidate pose (normalised frame)."""
    out: dict[str, float] = {}
    pts = est._visible_points(pose_n)
    for size in (320, 640):
        cos = est.point_cosines(image, K, pose_n, pts, size)
        for floor in (0.6, 0.7, 0.8):
            out[f"share>{floor}@{size}"] = float(np.mean(cos > floor))
        out[f"count>0.7@{size}"] = float(np.sum(cos > 0.7))
        out[f"mean cos@{size}"] = float(np.mean(cos))
    warp = est._crop_at(K, pose_n)
    feats = est._features(image, warp, est.cfg.query_keypoints, pose_n)
    qi, pi = match_to_model(est.model, feats.descriptors, est.cfg.query_ratio, pts)
    d = (np.linalg.norm(project_points(warp.K, warp.pose_to_crop(pose_n),
                                       est.model.points[pi]) - feats.keypoints[qi], axis=1)
         if len(qi) else np.zeros(0))
    for r in (3, 6, 12):
        out[f"matches<{r}px"] = float(np.sum(d < r))
    return out


def run(shots: int, limit: int, objects: list[int]) -> list[dict]:
    """Per query: its candidates (pose, verification score, alternative scores, errors)."""
    recs = []
    for obj in objects:
        task = bop.prepare_task(SHARED / "data" / "lmo", 2, obj, shots, limit=limit)
        queries, target = bop_queries(task)
        est = build_estimator("cascade", task.support, EstimatorOptions(
            extra={"min_score": 0.0, "consensus_deg": 0.0}))
        for q in queries:
            image = read_image(q.image_path)
            cands = []
            for c in est.estimate(image, q.K).candidates:
                pose = np.asarray(c.pose, float)
                e = metrics.pose_errors(pose, q.pose_gt, q.K, target.points, target.diameter,
                                        target.symmetric)
                cands.append({"pose": pose, "verification": c.score, "add01": e["add01"],
                              "prj5": e["prj5"],
                              **candidate_scores(est, image, q.K, est.frame.normalise_pose(pose))})
            recs.append({"object": obj, "query": q.name, "candidates": cands,
                         "errors": lambda p, q=q, t=target: metrics.pose_errors(
                             p, q.pose_gt, q.K, t.points, t.diameter, t.symmetric)})
    return recs


def tabulate(recs: list[dict]) -> dict:
    n = len(recs)
    keys = sorted({k for r in recs for c in r["candidates"] for k in c}
                  - {"pose", "add01", "prj5"})
    table = {"queries": n}

    def rate(picks):
        return {m: round(sum(bool(p and p[m]) for p in picks) / n, 3) for m in ("add01", "prj5")}

    table["oracle"] = {m: round(sum(any(c[m] for c in r["candidates"]) for r in recs) / n, 3)
                       for m in ("add01", "prj5")}
    table["picked by"] = {k: rate([max(r["candidates"], key=lambda c, k=k: c[k], default=None)
                                   for r in recs]) for k in keys}
    table["consensus"] = {}
    for deg in CONSENSUS_DEG:
        picks = []
        for r in recs:
            cs = sorted(r["candidates"], key=lambda c: -c["verification"])
            if not cs:
                picks.append(None)
                continue
            pose = consensus([[c["pose"]] for c in cs], deg, 0.1)[-1]
            picks.append(r["errors"](pose))
        table["consensus"][f"{deg:g} deg"] = rate(picks)
    return table


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shots", type=int, default=32)
    ap.add_argument("--limit", type=int, default=50)
    ap.add_argument("--objects", default="1,5,12")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    table = tabulate(run(args.shots, args.limit, [int(o) for o in args.objects.split(",")]))
    table.update(shots=args.shots, limit=args.limit)
    text = json.dumps(table, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
