"""Where the sparse model's points lie, and the depth the featuremetric stage reads from them.

    python -m model_export.diagnose_model_points --shots 32 --limit 50 \
        --json docs/eval/features/model_points_first50_32.json

For each LM-O object the default `cascade` model is built twice, with its points as
triangulated (`point_rounds=0`) and adjusted over the support views (the default).  Against
the LM-O mesh (read only here, never by the service): the points' median distance to the
nearest mesh vertex and how much further from the object's centre than that vertex they
lie (mm).  Then the 320-px featuremetric stage starts from each query's true pose, and the
table gives the signed depth change it makes (median, %) and the share of queries it leaves
within 1 % of the true depth, which ADD(S)-0.1d needs for the ape.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from service.datasets.bop import prepare_task
from service.estimators import EstimatorOptions, build_estimator
from service.evaluate import bop_queries
from service.support import read_image

VARIANTS = {"triangulated": {"point_rounds": 0}, "adjusted": {}}


def run(root: Path, objects, shots: int, limit: int) -> list[dict]:
    rows = []
    for obj in objects:
        task = prepare_task(root, 2, obj, shots, limit=limit)
        queries, _ = bop_queries(task)
        frame = task.support.frame
        mesh = frame.normalise_points(task.obj.points)
        mm = frame.half  # mm per normalised unit
        tree, centre = cKDTree(mesh), mesh.mean(0)
        images = [read_image(q.image_path) for q in queries]
        for name, extra in VARIANTS.items():
            est = build_estimator("cascade", task.support, EstimatorOptions(extra=extra))
            X = est.model.points
            dist, near = tree.query(X)
            outside = np.linalg.norm(X - centre, axis=1) - np.linalg.norm(mesh[near] - centre,
                                                                          axis=1)
            dz = []
            for q, image in zip(queries, images, strict=True):
                gt = frame.normalise_pose(q.pose_gt)
                pose = est.featuremetric(image, q.K, gt, est.cfg.crop_size)
                dz.append(100.0 * (pose[2, 3] / gt[2, 3] - 1.0))
            dz = np.asarray(dz)
            rows.append({"object": obj, "shots": shots, "points": name, "n_points": len(X),
                         "dist_mm": float(np.median(dist) * mm),
                         "outside_mm": float(np.median(outside) * mm),
                         "depth_change_pct": float(np.median(dz)),
                         "within_1pct": float(np.mean(np.abs(dz) < 1.0)), "n": len(dz)})
            print(_line(rows[-1]), flush=True)
    return rows


def _line(r: dict) -> str:
    return (f"| {r['object']} | {r['shots']} | {r['points']} | {r['n_points']} | "
            f"{r['dist_mm']:.1f} | {r['outside_mm']:+.1f} | {r['depth_change_pct']:+.2f} | "
            f"{100 * r['within_1pct']:.0f} |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=Path("../shared/data/lmo"))
    ap.add_argument("--objects", default="1,5,12")
    ap.add_argument("--shots", type=int, default=32)
    ap.add_argument("--limit", type=int, default=50)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    print("| object | shots | points | n | to mesh mm | outside mm | depth change % | "
          "within 1 % |\n|---|---|---|---|---|---|---|---|")
    rows = run(a.root, [int(o) for o in a.objects.split(",")], a.shots, a.limit)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
