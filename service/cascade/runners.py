"""What the cascade needs from the networks: one method per exported stage.

Every array is float32 NumPy; both the onnxruntime runners (service) and the
torch runners (model_export) implement this, so the orchestration in
`pipeline.py` exists once and the two back ends can be compared directly.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class StageRunners(Protocol):
    refiner_sizes: tuple[int, ...]  # volume edge per stage
    refiner_match: tuple  # per stage `config.Matching` or None
    detector_colour: bool  # the detector takes the query's colour map as a third input
    feature_outputs: tuple[str, ...]  # names of `features`' outputs (`feature_output_names`)

    def features(self, images: np.ndarray) -> tuple[np.ndarray, ...]:
        """(B,3,H,W) RGB 0..255 -> f8, f4, f2 maps [, the selector's s8] [, the trunk's
        t16], named by `feature_outputs`."""

    def detect(self, query_f8: np.ndarray, support_f8: np.ndarray, *colour: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(1,C,h,w), (N,C,16,16) [, colour map (1,1,h,w) when `detector_colour`] -> heat
        logits (1,h,w), log2 scale (1,h,w), offset (1,2,h,w)."""

    def select(self, query_f8: np.ndarray, support_f8: np.ndarray, view_dirs: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """(1,C,16,16), (1,N,R,C,16,16), (1,N,3) -> logits (1,N,R), residual angles (1,N,R)."""

    def refine(self, stage: int, query_map: np.ndarray, support_maps: np.ndarray,
               query_grid: np.ndarray, support_grid: np.ndarray, *match_grids: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(K,C,H,W), (K,V,C,H,W), (K,n³,2), (K,V,n³,2) [, (K,m³,2), (K,V,H,m³,2) for a stage
        with rotation matching [, (K,Ht,m³,2), (K,V,m³,2) with translation matching]] ->
        residual (K,6), logits, conf (K,)."""


def feature_output_names(retrieval: bool, trunk16: bool) -> tuple[str, ...]:
    """The feature stage's outputs in order: the pyramid f8, f4, f2; s8, the selector's own
    stride-8 map, when the model has a retrieval path; t16, the frozen ImageNet trunk's
    stride-16 map, when the model exports it for view retrieval (`retrieval.py`)."""
    return ("f8", "f4", "f2", *(("s8",) if retrieval else ()), *(("t16",) if trunk16 else ()))


def named_maps(names: tuple[str, ...], maps: tuple) -> dict:
    """A feature stage's outputs by name."""
    if len(names) != len(maps):
        raise ValueError(f"the feature stage gave {len(maps)} outputs for names {names}")
    return dict(zip(names, maps, strict=True))


def selector_map(named: dict):
    """The stride-8 map the selector reads: its own s8 when the model has a retrieval path,
    else the shared f8."""
    return named["s8"] if "s8" in named else named["f8"]
