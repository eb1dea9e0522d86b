"""Which verified pairs each mapping round uses (growth from the strongest pairs).

A single false pair (views from opposite sides of a near-symmetric object) that reaches
COLMAP's incremental mapper can fold the whole model, and on the cape such pairs pass
the two-view verification with as many confident matches as the weakest true pairs.
They are never among a view's strongest pairs, though.  So the first mapping uses
each view's `seed_pairs` pairs with the most confident inliers, and each later round
uses the verified pairs the last model supports:

- both views posed: the pair's inliers fit the model's epipolar geometry
  (`consistency.agreement`);
- one view posed: the unposed view's pose from that pair alone (PnP of its matches to
  the model's points) agrees with its pose from the view's other such pairs; of the
  groups of pairs that agree (rotation within `pose_agreement_deg`), the one with the
  most PnP inliers is kept when it has two pairs or one of the view's seed pairs; a
  seed pair whose matches give no PnP pose is kept too (the mapper decides);
- neither posed: a seed pair.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import rotation_angle
from .consistency import agreement, pose_from_pair
from .features import ViewKeypoints
from .verify import VerifiedPair


@dataclass
class MappedModel:
    poses: list[np.ndarray | None]  # per view, world -> camera (3x4)
    Ks: list[np.ndarray]
    points: np.ndarray  # (P, 3)
    point_of: list[np.ndarray | None]  # per posed view: index into points per keypoint, -1 none
    models: int  # reconstructions the mapper made

    def posed(self, k: int) -> bool:
        return self.poses[k] is not None


@dataclass(frozen=True)
class SelectionOptions:
    seed_pairs: int  # each view's strongest pairs in the first mapping
    min_agreement: float  # share of a posed pair's inliers that must fit the model
    max_error_px: float
    pose_agreement_deg: float  # PnP poses of one view from two pairs that agree
    min_pnp_inliers: int


def strongest(pairs: list[VerifiedPair], n: int, per_view: int) -> list[VerifiedPair]:
    """Each of the `n` views' `per_view` pairs with the most confident inliers (the most
    inliers for MNN matches, which have no confidence)."""
    def strength(p: VerifiedPair) -> tuple[int, int]:
        return p.confident, len(p.inliers)

    keep = set()
    for k in range(n):
        mine = sorted((p for p in pairs if k in (p.i, p.j)), key=strength, reverse=True)
        keep |= {(p.i, p.j) for p in mine[:per_view]}
    return [p for p in pairs if (p.i, p.j) in keep]


def _agreeing_group(candidates: list[tuple[VerifiedPair, np.ndarray, int]],
                    max_deg: float) -> list[VerifiedPair]:
    """The pairs whose poses of one view agree with the most PnP inliers in all."""
    best, best_weight = [], -1
    for _, pose, _ in candidates:
        group = [(p, w) for p, q, w in candidates
                 if np.degrees(rotation_angle(q[:, :3], pose[:, :3])) <= max_deg]
        weight = sum(w for _, w in group)
        if weight > best_weight:
            best, best_weight = [p for p, _ in group], weight
    return best


def supported(model: MappedModel, feats: list[ViewKeypoints], pairs: list[VerifiedPair],
              seeds: list[VerifiedPair], o: SelectionOptions) -> list[VerifiedPair]:
    """The pairs the next mapping uses, given the last model (module docstring)."""
    seed_keys = {(p.i, p.j) for p in seeds}
    keep, candidates = set(), {}
    for p in pairs:
        inl = p.inliers
        if model.posed(p.i) and model.posed(p.j):
            share = agreement(model.poses[p.i], model.Ks[p.i], model.poses[p.j], model.Ks[p.j],
                              feats[p.i].keypoints[inl[:, 0]], feats[p.j].keypoints[inl[:, 1]],
                              o.max_error_px)
            if share >= o.min_agreement:
                keep.add((p.i, p.j))
        elif model.posed(p.i) or model.posed(p.j):
            a, u, m = (p.i, p.j, inl) if model.posed(p.i) else (p.j, p.i, inl[:, ::-1])
            found = pose_from_pair(model.points, model.point_of[a], m, feats[u].keypoints,
                                   model.Ks[u], o.max_error_px, o.min_pnp_inliers)
            if found is not None:
                candidates.setdefault(u, []).append((p, *found))
            elif (p.i, p.j) in seed_keys:  # no evidence either way: the mapper decides
                keep.add((p.i, p.j))
        elif (p.i, p.j) in seed_keys:
            keep.add((p.i, p.j))
    for group in candidates.values():
        chosen = _agreeing_group(group, o.pose_agreement_deg)
        if len(chosen) >= 2 or any((p.i, p.j) in seed_keys for p in chosen):
            keep |= {(p.i, p.j) for p in chosen}
    return [p for p in pairs if (p.i, p.j) in keep]
