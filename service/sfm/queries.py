"""Pose queries on left-out views with recovered support poses against the given ones.

The support set built from the given poses (`datasets.dtu` / `datasets.folder`) is the
reference.  The recovered one has the same images, object frame and units, the
registered views only, and their SfM poses mapped into the given frame by the
similarity of the camera centres (the frame an SfM upload gets is its own; in an
evaluation the given frame is the one the queries' true poses are in).  Both run the
same estimator (the service's default, `cascade`) on the same left-out views, spread
evenly over the views outside the support split.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..datasets import dtu, folder
from ..datasets.dtu import DtuView
from ..estimators import build_estimator
from ..evaluate import dtu_queries, evaluate_queries
from ..support import SupportSet, SupportView
from .align import Similarity

DEFAULT_ESTIMATOR = "cascade"


@dataclass(frozen=True)
class QueryComparison:
    estimator: str
    queries: list[int]  # view indices of the left-out views
    support_views: int  # registered views in the recovered support set
    given_rotation_deg: list[float]  # per query, the given-pose support set's error
    recovered_rotation_deg: list[float]  # per query, the recovered-pose support set's error
    given_median_deg: float
    recovered_median_deg: float
    median_difference_deg: float  # recovered - given


def left_out(views: list[DtuView], count: int) -> list[DtuView]:
    """`count` views spread evenly over `views` (index order), all of them if fewer."""
    if count >= len(views):
        return list(views)
    return [views[i] for i in np.linspace(0, len(views) - 1, count).round().astype(int)]


def recovered_support(given: SupportSet, poses: list[np.ndarray | None],
                      Ks: list[np.ndarray], to_given: Similarity) -> SupportSet:
    """`given` with the registered views only, their poses the SfM's mapped by `to_given`."""
    views = [SupportView(v.image, np.asarray(K, float), to_given.apply_to_pose(p), v.name)
             for v, p, K in zip(given.views, poses, Ks, strict=True) if p is not None]
    return SupportSet(given.id, given.frame, views, given.units, dict(given.meta))


def compare_queries(dataset: str, root: str | Path, shots: int, poses: list[np.ndarray | None],
                    Ks: list[np.ndarray], to_given: Similarity, count: int = 16,
                    estimator: str = DEFAULT_ESTIMATOR) -> QueryComparison:
    """Median rotation errors of `count` left-out queries with the given and the recovered
    poses of the first `shots` views of the support split (`poses`/`Ks` per support view,
    None where not registered)."""
    reader = dtu if dataset == "dtu" else folder
    scene = reader.load(root)
    support_views, rest = reader.split_support_queries(scene, shots)
    chosen = left_out(rest, count)
    queries, target = dtu_queries(scene, chosen)
    given = reader.build_support_set(scene, support_views)
    recovered = recovered_support(given, poses, Ks, to_given)
    errors = []
    for support in (given, recovered):
        target.frame = support.frame
        records = evaluate_queries(build_estimator(estimator, support), queries, target)
        errors.append([float(r["rot_err_deg"]) for r in records])
    med = [float(np.median(e)) for e in errors]
    return QueryComparison(estimator, [v.index for v in chosen], len(recovered.views),
                           [round(e, 3) for e in errors[0]], [round(e, 3) for e in errors[1]],
                           med[0], med[1], med[1] - med[0])
