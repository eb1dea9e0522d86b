"""The estimator interface: build from a support set once, then estimate per query image.

Every estimator declares its own options as one pydantic model, `Options` (a subclass of
`EstimatorParams`: unknown keys refused, ranges checked), and registers itself by name::

    class MyOptions(EstimatorParams):
        radius: float = Field(0.8, gt=0, le=1, description="...")

    @register("my-estimator")
    class MyEstimator(Estimator):
        Options = MyOptions

        def __init__(self, support, options=None):
            super().__init__(support, options)  # sets self.params, a checked MyOptions
            ...

`EstimatorOptions.extra` (from `CAS6D_ESTIMATOR_OPTIONS` or the evaluation CLI's
`--option`) is validated against `Options` by `parse_options`, which raises `OptionsError`
with one line naming the bad key; `register` refuses a class whose `Options` does not
refuse unknown keys.  `docs/configuration.md` is generated from these models
(`service.config_doc`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import IO, Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from ..support import SupportSet


class EstimatorParams(BaseModel):
    """Base of the estimators' option models: frozen, unknown keys refused."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class NoOptions(EstimatorParams):
    """An estimator without options."""


class OptionsError(ValueError):
    """Estimator options that its `Options` model refuses; the message is one line."""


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
    """How an estimator is built and asked: `top_k`, `stages` and `prior_pose` may change
    per query (the API's `options`); `extra` holds the estimator's own options (a mapping
    checked against its `Options`, or an instance of it); `prepared` is a kept per-object
    preparation (`Estimator.load_prepared`) for the estimator to use instead of computing
    it."""

    top_k: int = 3
    stages: int | None = None
    extra: Mapping[str, Any] | EstimatorParams = field(default_factory=dict)
    prior_pose: np.ndarray | None = None  # (3,4) or (K,3,4) object -> camera, user units
    prepared: Any = None


class Estimator(ABC):
    """Prepared for one object.  Subclasses do their per-object work in `__init__`."""

    name: str = "base"
    Options: ClassVar[type[EstimatorParams]] = NoOptions
    # per-object data worth keeping between restarts (`save_prepared`), or None
    prepared: Any = None

    def __init__(self, support: SupportSet, options: EstimatorOptions | None = None) -> None:
        self.support = support
        self.options = options or EstimatorOptions()
        self.params = parse_options(type(self), self.options.extra)

    @abstractmethod
    def estimate(self, image: np.ndarray, K: np.ndarray) -> PoseEstimate:
        """`image` is HxWx3 RGB uint8, `K` the query intrinsics."""

    # -- per-object preparation kept on disk (optional) --------------------------------------
    @classmethod
    def prepared_key(cls) -> str | None:
        """What a kept preparation depends on besides the object version (e.g. the feature
        network's hash), so a changed model never reads an old one; None: nothing is kept."""
        return None

    def save_prepared(self, f: IO[bytes]) -> None:
        """Write `self.prepared` to a binary file (for estimators with a `prepared_key`)."""
        raise NotImplementedError(f"{self.name} keeps no preparation")

    @classmethod
    def load_prepared(cls, f: IO[bytes]) -> Any:
        """Read what `save_prepared` wrote; raises ValueError when it is unusable."""
        raise NotImplementedError(f"{cls.name} keeps no preparation")


def parse_options(cls: type[Estimator], extra: Mapping[str, Any] | EstimatorParams
                  ) -> EstimatorParams:
    """`extra` checked against `cls.Options`; raises `OptionsError` (one line) naming every
    refused key."""
    if isinstance(extra, cls.Options):
        return extra
    if isinstance(extra, BaseModel):
        extra = extra.model_dump()
    try:
        return cls.Options.model_validate(dict(extra))
    except ValidationError as exc:
        raise OptionsError(describe_errors(cls.name, cls.Options, exc)) from None


def describe_errors(name: str, model: type[BaseModel], exc: ValidationError) -> str:
    """A pydantic validation error as one line: `estimator NAME option KEY: why; ...`."""
    parts = []
    for e in exc.errors(include_url=False):
        key = ".".join(str(p) for p in e["loc"]) or "options"
        if e["type"] == "extra_forbidden" and len(e["loc"]) == 1:
            why = f"unknown option (known: {', '.join(model.model_fields)})"
        else:
            why = e["msg"]
        parts.append(f"option {key!r}: {why}")
    return f"estimator {name!r}: " + "; ".join(parts)


_REGISTRY: dict[str, type[Estimator]] = {}


def register(name: str):
    """Class decorator: make an estimator available by `name`.  Its `Options` must be an
    `EstimatorParams` model (unknown keys refused)."""

    def deco(cls):
        opts = getattr(cls, "Options", None)
        if not (isinstance(opts, type) and issubclass(opts, BaseModel)
                and opts.model_config.get("extra") == "forbid"):
            raise TypeError(f"estimator {name!r}: Options must be a pydantic model that "
                            f"forbids unknown keys (subclass EstimatorParams)")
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


def validate_options(name: str, extra: Mapping[str, Any]) -> EstimatorParams:
    """The options of the estimator registered as `name`, checked (`parse_options`)."""
    return parse_options(estimator_class(name), extra)


def build_estimator(
    name: str, support: SupportSet, options: EstimatorOptions | None = None
) -> Estimator:
    return estimator_class(name)(support, options)


def _load_builtin() -> None:
    # Imported lazily so that importing the interface never pulls every estimator.
    from . import cascade, learned_cascade, nearest_view, sift_pnp  # noqa: F401
