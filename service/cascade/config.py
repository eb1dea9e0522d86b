"""Runtime settings of the cascade; network shapes come from the model manifest.

`CascadeConfig` is a pydantic model (frozen, unknown keys refused, ranges checked): the
cascade estimator's options (`service.estimators.cascade.CascadeOptions`) extend it, so a
setting is declared, documented and checked in one place.
"""

from __future__ import annotations

from typing import ClassVar, Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from ..geometry.cascade import rotation_hypotheses, translation_hypotheses


class CascadeConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    crop_size: ClassVar[int] = 128  # the networks' crop edge (pixels)

    stages: int = Field(3, ge=0, description="refiner stages to run (at most the model's)")
    detect_max_sides: tuple[int, ...] = Field(
        (320,), min_length=1,
        description="long side(s) of the query image for detection, pixels (each >= 32)")
    detector_supports: int = Field(
        16, ge=1, description="support views (FPS order) whose features the detector matches")
    detect_peaks: int = Field(
        3, ge=1, description="heat-map peaks checked by the selector; 1: the highest only")
    refiner_supports: int = Field(
        6, ge=1, description="support views nearest the candidate the refiner compares with")
    align: Literal["nearest", "exact"] = Field(
        "nearest",
        description="support crops turned to the nearest prepared rotation with features "
                    "kept per object (nearest), or cut and run through the feature network "
                    "per query (exact)")
    rotations_deg: tuple[float, ...] = Field(
        (-90.0, -45.0, 0.0, 45.0, 90.0), min_length=1,
        description="in-plane rotations the support crops are prepared at, degrees")
    rotation_only_stages: tuple[int, ...] = Field(
        (), description="refiner stages (from 1) whose image-plane offset and scale outputs "
                        "are not applied: they turn the pose and keep its position")
    rank: Literal["consensus", "initial"] = Field(
        "consensus",
        description="best of K: by the agreement of the refined rotations (consensus, "
                    "`ranking.py`), or in the order the candidates came in (initial)")
    consensus_deg: float = Field(
        30.0, gt=0, allow_inf_nan=False,
        description="width of the agreement's Gaussian kernel, degrees")
    box_search: tuple[tuple[float, float], ...] = Field(
        ((0.08, 0.15), (0.04, 0.07)),
        description="box search rounds of [centre step / object diameter, log2 scale step]: "
                    "each tries 3 x 3 centres x 3 scales about the box and keeps the crop "
                    "the selector finds most like the supports; []: no search")
    box_search_views: int = Field(
        4, ge=1, description="views scored in the box search: the selector's first ones")
    trunk_weight: float = Field(
        0.5, ge=0, allow_inf_nan=False,
        description="weight of the frozen trunk's stride-16 cosine in the views' ranking "
                    "(`retrieval.py`), for a model that exports that map; 0: the selector's "
                    "logits alone")

    @field_validator("detect_max_sides")
    @classmethod
    def _sides(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if min(v) < 32:
            raise ValueError(f"each side must be >= 32, got {list(v)}")
        return v

    @field_validator("rotation_only_stages")
    @classmethod
    def _stages_from_one(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if any(s < 1 for s in v):
            raise ValueError(f"stage numbers from 1, got {list(v)}")
        return v

    @field_validator("box_search")
    @classmethod
    def _rounds(cls, v: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
        for r in v:
            if not all(np.isfinite(r)) or min(r) < 0:
                raise ValueError(f"each round is [centre step, log2 scale step], both >= 0; "
                                 f"got {list(r)}")
        return v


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
