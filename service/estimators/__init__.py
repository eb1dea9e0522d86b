"""Pose estimators behind one interface (classical baselines and the learned cascade)."""

from .base import (
    Candidate,
    Estimator,
    EstimatorOptions,
    EstimatorParams,
    OptionsError,
    PoseEstimate,
    available,
    build_estimator,
    estimator_class,
    register,
    validate_options,
)

__all__ = [
    "Candidate",
    "Estimator",
    "EstimatorOptions",
    "EstimatorParams",
    "OptionsError",
    "PoseEstimate",
    "available",
    "build_estimator",
    "estimator_class",
    "register",
    "validate_options",
]
