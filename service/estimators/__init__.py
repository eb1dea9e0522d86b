"""Pose estimators behind one interface (classical baselines and the learned cascade)."""

from .base import (
    Candidate,
    Estimator,
    EstimatorOptions,
    PoseEstimate,
    available,
    build_estimator,
    estimator_class,
    register,
)

__all__ = [
    "Candidate",
    "Estimator",
    "EstimatorOptions",
    "PoseEstimate",
    "available",
    "build_estimator",
    "estimator_class",
    "register",
]
