"""Runtime settings of the cascade; network shapes come from the model manifest."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..geometry.cascade import rotation_hypotheses, translation_hypotheses

RANKS = ("initial", "confidence", "consensus", "appearance")


@dataclass(frozen=True)
class CascadeConfig:
    top_k: int = 3
    stages: int = 3  # how many refiner stages to run (<= the model's)
    detect_max_sides: tuple[int, ...] = (320,)  # query long side(s) for detection, /32
    detector_supports: int = 16
    detect_peaks: int = 3  # heat-map peaks verified by the selector; 1 = the highest only
    refiner_supports: int = 6
    # support views turned to the nearest prepared rotation, features cached per object
    # ("nearest"), or cut and run through the feature network per query ("exact")
    align: str = "nearest"
    rotations_deg: tuple[float, ...] = (-90.0, -45.0, 0.0, 45.0, 90.0)
    crop_size: int = 128
    # refiner stages (1-based) whose image-plane offset and scale outputs are not applied:
    # they turn the pose and keep its position; () applies every output of every stage.
    # [1] from the template poses (init="template") scored better on three of the four
    # held-out LM-O figures (README, "Stage 1 from the template poses")
    rotation_only_stages: tuple[int, ...] = ()
    # refiner stages whose log2 scale output is not applied: they turn the pose and move it
    # in the image plane, and keep its depth (from the true LM-O pose the refiner's depth
    # drifts further by 3-13 %: README, "The refiner's translation on LM-O"); [2, 3] with
    # rotation_only_stages=[1] from the template poses scored lower on all four first-50
    # LM-O figures (README, "Stage 1 from the template poses"), so the template's box depth
    # is worse than the refiner's
    fixed_depth_stages: tuple[int, ...] = ()
    # the refiner's support crops (by their known poses) and query crops (by the candidate's
    # pose as the refiner starts) with everything outside the projected extent box set to
    # grey (`geometry.extent`), its corners moved from the centre by `grey_box_scale`, to
    # take the photos' surroundings out of the refiner's depth (README, "It is the
    # surroundings"); on the first 50 LM-O queries it scored below the photos, with `cpu-5`
    # and with a refiner trained on greyed crops (README, "Run 12").  Needs the extent box
    # (`ObjectFrame.corners`); the detector and the selector still see the photos
    grey_surroundings: bool = False
    grey_box_scale: float = 1.1
    # depth self-calibration on the support set: > 0 refines this many support photos (FPS
    # order) from their known poses, each with itself left out of the refiner's references,
    # and divides every refined pose's distance by 2^(the median log2 depth change they
    # showed).  On LM-O the refiner pushes the object further by a share that its support
    # photos show too (README, "Depth calibrated on the support set"); 0: off
    depth_calibration_views: int = 0
    # best of K: by agreement of the refined rotations ("consensus", `ranking.py`: a
    # Gaussian kernel of width `consensus_deg` weighted by the selector's probabilities),
    # in the order the candidates came in, the selector's score or the initialiser's own
    # ranking ("initial"), by the refiner's confidence ("confidence"; ranks worse: LM-O,
    # cpu-2, K=3 median rotation error 76° against 51° for K=1), or by the trunk's cosine of
    # the query cut at each refined pose with the nearest support crops ("appearance";
    # behind agreement on the first 50 LM-O queries per object)
    rank: str = "consensus"
    consensus_deg: float = 30.0
    # rank="appearance": the query cut at each refined pose, turned to the nearest support
    # views' crops, compared with them by the frozen trunk's cosine (needs t16), over this
    # many nearest views
    appearance_views: int = 1
    # the candidates' weights in the agreement: softmax of the selector's raw logits
    # ("logits") or of the views' ranking scores, fused with the trunk ("view_score")
    consensus_weights: str = "logits"
    # box search: rounds of (centre step / object diameter, log2 scale step); each round
    # tries the 3 x 3 centres x 3 scales around the current box and keeps the crop the
    # selector finds most like the supports (its logits' log-sum-exp over the views kept)
    box_search: tuple[tuple[float, float], ...] = ((0.08, 0.15), (0.04, 0.07))
    box_search_views: int = 4  # views scored in the search: the selector's first ones
    # weight of the frozen trunk's stride-16 cosine in the views' ranking (`retrieval.py`),
    # for a model that exports that map (t16); 0: the selector's logits alone.  0.5 of
    # 0.5 / 1 / 2 had the best top-1 and top-3 on the first 50 LM-O queries per object at 16
    # and 32 shots (true boxes, `model_export.diagnose --fuse-weight`)
    trunk_weight: float = 0.5
    # weight of the trunk's best cosine (against the views scored) in the evidence by which
    # the detection check and the box search compare crops (`crop_evidence`); 0: the
    # selector's logits alone
    evidence_trunk_weight: float = 0.0

    def refiner_grey_scale(self, has_box: bool) -> float:
        """The box scale the refiner's support maps are greyed with for an object with or
        without an extent box; 0: not greyed."""
        return self.grey_box_scale if self.grey_surroundings and has_box else 0.0

    def __post_init__(self) -> None:
        if self.rank not in RANKS:
            raise ValueError(f"option rank must be one of {', '.join(map(repr, RANKS))}, "
                             f"got {self.rank!r}")
        if self.consensus_weights not in ("logits", "view_score"):
            raise ValueError(f"option consensus_weights must be 'logits' or 'view_score', got "
                             f"{self.consensus_weights!r}")
        if not (np.isfinite(self.consensus_deg) and self.consensus_deg > 0):
            raise ValueError(f"option consensus_deg must be a positive number of degrees, got "
                             f"{self.consensus_deg!r}")
        for r in self.box_search:
            if len(r) != 2 or not all(np.isfinite(r)) or min(r) < 0:
                raise ValueError(f"option box_search: each round is [centre step, log2 scale "
                                 f"step], both >= 0; got {list(r)!r}")
        for name in ("rotation_only_stages", "fixed_depth_stages"):
            stages = getattr(self, name)
            if any(int(s) != s or s < 1 for s in stages):
                raise ValueError(f"option {name}: stage numbers from 1, got {list(stages)!r}")
        if not (np.isfinite(self.grey_box_scale) and self.grey_box_scale > 0):
            raise ValueError(f"option grey_box_scale must be a number > 0, got "
                             f"{self.grey_box_scale!r}")
        if self.depth_calibration_views < 0:
            raise ValueError(f"option depth_calibration_views must be >= 0, got "
                             f"{self.depth_calibration_views!r}")
        if self.appearance_views < 1:
            raise ValueError(f"option appearance_views must be >= 1, got "
                             f"{self.appearance_views!r}")
        if self.detect_peaks < 1:
            raise ValueError(f"option detect_peaks must be >= 1, got {self.detect_peaks!r}")
        if not (np.isfinite(self.trunk_weight) and self.trunk_weight >= 0):
            raise ValueError(f"option trunk_weight must be a number >= 0, got "
                             f"{self.trunk_weight!r}")
        if not (np.isfinite(self.evidence_trunk_weight) and self.evidence_trunk_weight >= 0):
            raise ValueError(f"option evidence_trunk_weight must be a number >= 0, got "
                             f"{self.evidence_trunk_weight!r}")
        if self.box_search_views < 1:
            raise ValueError(f"option box_search_views must be >= 1, got "
                             f"{self.box_search_views!r}")


class Matching(NamedTuple):
    """One refiner stage's matching: the cube compared with the query under each hypothesis."""

    size: int  # cube edge
    rotations: np.ndarray  # (3·bins, 3) axis-angle hypotheses, one rotation component each
    translations: np.ndarray | None = None  # (3·bins, 6) offset / scale hypotheses, or None


def refiner_matching(refiner: dict) -> tuple[Matching | None, ...]:
    """Per refiner stage, its `Matching` or None: read from the model config (checkpoint or
    manifest), so both back ends build the same grids.  Translation hypotheses only with
    `match_translation` (configs from before it existed have none)."""
    sizes = tuple(refiner.get("match_sizes", ()))
    out = []
    for s in range(len(refiner["volume_sizes"])):
        if s >= len(sizes) or not sizes[s]:
            out.append(None)
            continue
        f, bins = refiner["anneal"] ** s, int(refiner["bins"][s])
        shifts = (translation_hypotheses(refiner["range_offset"] * f,
                                         refiner["range_scale"] * f, bins)
                  if refiner.get("match_translation", False) else None)
        out.append(Matching(int(sizes[s]), rotation_hypotheses(refiner["range_rot"] * f, bins),
                            shifts))
    return tuple(out)
