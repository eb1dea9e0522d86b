"""Refiners from a perturbed true pose on LM-O: which one pins the pose down on photos?

    python -m model_export.diagnose_refinement --shots 32 --limit 50 \
        --json docs/eval/features/refiners_first50_32.json

For each query (true box known through the true pose), the true pose is perturbed by a
rotation of `--rot-deg` about a random axis, a depth factor drawn in ±`--depth`, and an
image-plane shift of up to `--shift` of the object diameter (fixed seed), and each refiner
starts from that pose:

- `cpu-5`: the learned cascade refiner (3 stages, ONNX), started from the pose (`prior_pose`);
- `pnp`: the feature cascade's PnP stages (XFeat matches gated by halved radii);
- `featuremetric`: Levenberg-Marquardt on XFeat's dense descriptors at the model points;
- `pnp+featuremetric`: the feature cascade's refinement as shipped.

The table gives the share of queries reaching ADD(S)-0.1d and Prj-5, and the median
rotation and depth errors, per object.  It reads only LM-O's ground truth for the
evaluation; nothing is trained.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from service import metrics
from service.datasets.bop import prepare_task
from service.estimators import EstimatorOptions, build_estimator
from service.evaluate import bop_queries
from service.geometry import axis_angle_to_matrix, make_pose
from service.support import read_image

REFINERS = ("start", "cpu-5", "pnp", "featuremetric", "pnp+featuremetric")


def perturb(pose_n: np.ndarray, rng: np.random.Generator, rot_deg: float, depth: float,
            shift: float) -> np.ndarray:
    """The normalised pose turned by `rot_deg` about a random axis through the object centre,
    its distance scaled by 1 ± `depth`, and its centre moved in the image plane by up to
    `shift` of the diameter (2 normalised units)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = axis_angle_to_matrix(np.radians(rot_deg) * axis) @ pose_n[:, :3]
    t = pose_n[:, 3] * (1.0 + rng.uniform(-depth, depth))
    t = t + np.r_[rng.uniform(-1, 1, 2) * shift * 2.0, 0.0]
    return make_pose(R, t)


def run(root, objects, shots: int, limit: int, skip: int, rot_deg: float, depth: float,
        shift: float, seed: int) -> list[dict]:
    rows = []
    for obj in objects:
        task = prepare_task(root, 2, obj, shots, limit=limit, skip=skip)
        queries, target = bop_queries(task)
        frame = task.support.frame
        feat = build_estimator("cascade", task.support)
        learned = build_estimator("learned-cascade", task.support)
        rng = np.random.default_rng(seed)
        errs: dict[str, list[dict]] = {r: [] for r in REFINERS}
        for q in queries:
            image = read_image(q.image_path)
            gt_n = frame.normalise_pose(q.pose_gt)
            start = perturb(gt_n, rng, rot_deg, depth, shift)
            pnp_stages = feat.refine(image, q.K, start)
            pnp_only = pnp_stages[len(feat.cfg.stage_radii) - 1]
            learned.options = EstimatorOptions(prior_pose=frame.denormalise_pose(start)[None])
            poses = {
                "start": start,
                "cpu-5": frame.normalise_pose(learned.estimate(image, q.K).pose),
                "pnp": pnp_only,
                "featuremetric": feat.featuremetric(image, q.K, start),
                "pnp+featuremetric": pnp_stages[-1],
            }
            for name, p in poses.items():
                e = metrics.pose_errors(frame.denormalise_pose(p), q.pose_gt, q.K,
                                        target.points, target.diameter, target.symmetric)
                e["depth_err"] = abs(float(p[2, 3] / gt_n[2, 3]) - 1.0)
                errs[name].append(e)
        for name, es in errs.items():
            rows.append({"object": obj, "shots": shots, "refiner": name, "n": len(es),
                         "add01": float(np.mean([e["add01"] for e in es])),
                         "prj5": float(np.mean([e["prj5"] for e in es])),
                         "rot_median_deg": float(np.median([e["rot_err_deg"] for e in es])),
                         "depth_median": float(np.median([e["depth_err"] for e in es]))})
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| object | shots | refiner | n | ADD(S)-0.1d % | Prj-5 % | rot med ° | "
             "depth err med % |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['object']} | {r['shots']} | {r['refiner']} | {r['n']} | "
                     f"{100 * r['add01']:.1f} | {100 * r['prj5']:.1f} | "
                     f"{r['rot_median_deg']:.2f} | {100 * r['depth_median']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=Path("../shared/data/lmo"))
    ap.add_argument("--objects", default="1,5,12")
    ap.add_argument("--shots", type=int, default=32)
    ap.add_argument("--limit", type=int, default=50)
    ap.add_argument("--skip", type=int, default=0)
    ap.add_argument("--rot-deg", type=float, default=15.0)
    ap.add_argument("--depth", type=float, default=0.10)
    ap.add_argument("--shift", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    rows = run(a.root, [int(o) for o in a.objects.split(",")], a.shots, a.limit, a.skip,
               a.rot_deg, a.depth, a.shift, a.seed)
    print(table(rows))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
