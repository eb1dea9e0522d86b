"""The estimator interface: build from a support set once, then estimate per query image."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..support import SupportSet


@dataclass
class Candidate:
    pose: np.ndarray  # 3x4 object -> camera, user units
    score: float
    view_index: int | None = None


@dataclass
class PoseEstimate:
    """One query's answer.  `pose` is object -> camera in the support set's units."""

    pose: np.ndarray | None
    score: float
    box: np.ndarray | None = None  # [x0, y0, x1, y1] detected box, pixels
    candidates: list[Candidate] = field(default_factory=list)
    timing_ms: dict[str, float] = field(default_factory=dict)
    stage_poses: list[np.ndarray] = field(default_factory=list)  # pose after init and each stage

    @property
    def found(self) -> bool:
        return self.pose is not None


@dataclass
class EstimatorOptions:
    top_k: int = 3
    stages: int | None = None
    extra: dict = field(default_factory=dict)


class Estimator(ABC):
    """Prepared for one object.  Subclasses do their per-object work in `__init__`."""

    name: str = "base"

    def __init__(self, support: SupportSet, options: EstimatorOptions | None = None) -> None:
        self.support = support
        self.options = options or EstimatorOptions()

    @abstractmethod
    def estimate(self, image: np.ndarray, K: np.ndarray) -> PoseEstimate:
        """`image` is HxWx3 RGB uint8, `K` the query intrinsics."""


_REGISTRY: dict[str, Callable[..., Estimator]] = {}


def register(name: str):
    def deco(cls):
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def available() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def estimator_class(name: str) -> type[Estimator]:
    """The registered class (for class-level hooks such as `check_ready`)."""
    _load_builtin()
    if name not in _REGISTRY:
        raise KeyError(f"unknown estimator {name!r}; available: {sorted(_REGISTRY)}")
    return _REGISTRY[name]


def build_estimator(
    name: str, support: SupportSet, options: EstimatorOptions | None = None
) -> Estimator:
    return estimator_class(name)(support, options)


def _load_builtin() -> None:
    # Imported lazily so that importing the interface never pulls every estimator.
    from . import cascade, nearest_view, sift_pnp  # noqa: F401
