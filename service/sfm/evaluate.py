"""Measure `estimate_poses` on a posed capture with its poses removed.

    python -m service.sfm.evaluate --root ../shared/data/captures/mold_gold_cape --views 32
    python -m service.sfm.evaluate --dataset dtu --root ../shared/data/dtu_scan24 --views 32

The views are the first `--views` of the farthest-point order the support split uses.
Their poses are dropped, the SfM runs on the images and intrinsics, and the registered
views' poses are aligned to the given ones by the similarity of their camera centres.
Reported: the share registered, the median rotation error (degrees), the median
camera-centre error as a percentage of the ring radius (the given centres' mean distance
from their centroid) and the wall time.  With `--queries N`, N views left out of the
support split are queried (the `cascade` estimator) with the recovered and with the given
support poses (`queries`), and the median rotation errors are compared.  `acceptance`
says which of issue 28's targets the run meets.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from ..datasets import dtu, folder
from ..datasets.dtu import DtuView
from .align import Similarity, aligned_pose_errors, ring_radius
from .mapping import SfmOptions, SfmResult, SfmView, estimate_poses
from .queries import QueryComparison, compare_queries


@dataclass(frozen=True)
class SfmMeasurement:
    dataset: str
    views: int
    registered: int
    registered_share: float
    median_rotation_deg: float
    max_rotation_deg: float
    median_centre_pct: float  # of the ring radius
    max_centre_pct: float
    ring_radius: float  # given units
    pairs_matched: int
    pairs_verified: int
    pairs_dropped: int  # verified, then contradicted by the reconstruction
    points: int
    wall_s: float
    timing_s: dict[str, float]
    rotation_deg: list[float | None]  # per view, None where not registered
    focal_ratio: float  # median estimated / given focal length (1 unless refined)
    queries: QueryComparison | None = None  # left-out queries, recovered vs given poses
    acceptance: dict[str, bool] | None = None  # issue 28's targets (`acceptance`)


TARGETS = {"registered_share": 0.95, "median_rotation_deg": 1.0, "median_centre_pct": 1.0,
           "wall_s": 120.0, "query_difference_deg": 1.0}


def acceptance(m: SfmMeasurement) -> dict[str, bool]:
    """Issue 28's targets for an unposed support set: at least 95 % registered, median
    rotation error <= 1 deg and centre error <= 1 % of the ring radius, <= 120 s, and (when
    measured) left-out queries at most 1 deg worse in median rotation than with the given
    poses."""
    out = {
        "registered_share": m.registered_share >= TARGETS["registered_share"],
        "median_rotation_deg": m.median_rotation_deg <= TARGETS["median_rotation_deg"],
        "median_centre_pct": m.median_centre_pct <= TARGETS["median_centre_pct"],
        "wall_s": m.wall_s <= TARGETS["wall_s"],
    }
    if m.queries is not None:
        out["query_difference_deg"] = (m.queries.median_difference_deg
                                       <= TARGETS["query_difference_deg"])
    return out


def select_views(dataset: str, root: str | Path, count: int) -> list[DtuView]:
    """The first `count` views of the support split's farthest-point order."""
    if dataset == "dtu":
        return dtu.split_support_queries(dtu.load_scene(root), count)[0]
    return folder.split_support_queries(folder.load(root), count)[0]


def _mask(view: DtuView) -> np.ndarray | None:
    if view.mask_path is None:
        return None
    m = cv2.imread(str(view.mask_path), cv2.IMREAD_GRAYSCALE)
    return None if m is None else m > 127


def measure(dataset: str, views: list[DtuView], options: SfmOptions | None = None, *,
            masks: bool = False, progress=None) -> SfmMeasurement:
    """Runs the SfM on `views` without their poses and compares with the given poses."""
    return measure_result(dataset, views, options, masks=masks, progress=progress)[0]


def measure_result(dataset: str, views: list[DtuView], options: SfmOptions | None = None, *,
                   masks: bool = False, progress=None
                   ) -> tuple[SfmMeasurement, SfmResult, Similarity | None]:
    """`measure`, with the SfM's result and the similarity from its frame to the given one
    (None with fewer than 3 views registered)."""
    inputs = [SfmView(v.read_image(), v.K, _mask(v) if masks else None) for v in views]
    t0 = time.perf_counter()
    result = estimate_poses(inputs, options, progress=progress)
    wall = time.perf_counter() - t0
    reg = np.flatnonzero(result.registered)
    given = [v.pose for v in views]
    radius = ring_radius(given)
    to_given = None
    if len(reg) >= 3:
        err = aligned_pose_errors([result.poses[i] for i in reg], [given[i] for i in reg])
        rot, centre = err.rotation_deg, 100.0 * err.centre / radius
        to_given = err.similarity
    else:
        rot = centre = np.full(1, np.nan)
    per_view: list[float | None] = [None] * len(views)
    for k, i in enumerate(reg if len(reg) >= 3 else []):
        per_view[i] = round(float(rot[k]), 3)
    m = SfmMeasurement(
        dataset, len(views), len(reg), len(reg) / len(views), float(np.median(rot)),
        float(np.max(rot)), float(np.median(centre)), float(np.max(centre)), radius,
        result.pairs_matched, result.pairs_verified, result.pairs_dropped, len(result.points),
        wall,
        {k: round(v, 2) for k, v in result.timing_s.items()}, per_view,
        float(np.median([result.K[i][0, 0] / views[i].K[0, 0] for i in reg])) if len(reg)
        else float("nan"))
    return m, result, to_given


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.sfm.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", choices=["folder", "dtu"], default="folder")
    p.add_argument("--root", required=True)
    p.add_argument("--views", type=int, default=32)
    p.add_argument("--keypoints", type=int, default=SfmOptions.keypoints)
    p.add_argument("--matcher", choices=["lighterglue", "mnn"], default=SfmOptions.matcher)
    p.add_argument("--pairs-per-view", type=int, default=SfmOptions.pairs_per_view,
                   help="views matched with each view (n - 1 or more: all pairs)")
    p.add_argument("--min-confident", type=int, default=SfmOptions.min_confident)
    p.add_argument("--seed-pairs", type=int, default=SfmOptions.seed_pairs)
    p.add_argument("--threads", type=int, default=SfmOptions.threads, help="COLMAP threads")
    p.add_argument("--min-similarity", type=float, default=SfmOptions.min_similarity)
    p.add_argument("--ratio", type=float, default=SfmOptions.ratio)
    p.add_argument("--min-inliers", type=int, default=SfmOptions.min_inliers)
    p.add_argument("--ransac-trials", type=int, default=SfmOptions.ransac_trials)
    p.add_argument("--refine-focal", action="store_true")
    p.add_argument("--no-two-view-tracks", dest="two_view_tracks", action="store_false",
                   help="leave points seen in two views only untriangulated (COLMAP's default)")
    p.add_argument("--masks", action="store_true", help="keypoints on the object masks only")
    p.add_argument("--queries", type=int, default=0,
                   help="left-out views to query with recovered and given poses (0: none)")
    p.add_argument("--json", type=Path, help="write the measurement here")
    a = p.parse_args(argv)
    views = select_views(a.dataset, a.root, a.views)
    opts = SfmOptions(keypoints=a.keypoints, matcher=a.matcher,
                      pairs_per_view=a.pairs_per_view, min_confident=a.min_confident,
                      seed_pairs=a.seed_pairs, threads=a.threads,
                      min_similarity=a.min_similarity, ratio=a.ratio,
                      min_inliers=a.min_inliers, ransac_trials=a.ransac_trials,
                      two_view_tracks=a.two_view_tracks, refine_focal=a.refine_focal)
    m, result, to_given = measure_result(a.dataset, views, opts, masks=a.masks)
    if a.queries and to_given is not None:
        m = replace(m, queries=compare_queries(a.dataset, a.root, a.views, result.poses,
                                               result.K, to_given, a.queries))
    m = replace(m, acceptance=acceptance(m))
    text = json.dumps(asdict(m), indent=2)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
