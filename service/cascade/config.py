"""Runtime settings of the cascade; network shapes come from the model manifest."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CascadeConfig:
    top_k: int = 3
    stages: int = 3  # how many refiner stages to run (<= the model's)
    detect_max_sides: tuple[int, ...] = (320,)  # query long side(s) for detection, /32
    detector_supports: int = 16
    refiner_supports: int = 6
    # support views turned to the nearest prepared rotation, features cached per object
    # ("nearest"), or cut and run through the feature network per query ("exact")
    align: str = "nearest"
    rotations_deg: tuple[float, ...] = (-90.0, -45.0, 0.0, 45.0, 90.0)
    crop_size: int = 128
