"""A test-only estimator that knows the answer: registers "oracle-test".

It looks the query image up (by `image_key`) in a ground-truth map given through
`EstimatorOptions.extra`: `gt_map` ({key: 3x4 pose}) or `gt_file` (a JSON file of the
same).  Other extras: `noise_deg` (rotate the answer about a fixed axis through the
object origin), `fail_every` (every n-th query returns no pose), `stage_noise_deg`
(a list: one stage pose per entry, the gt rotated by that many degrees).  Unknown
images get no pose.  Import it with `--estimator-module tests.oracle_estimator`.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
from pydantic import Field

from service.estimators import Estimator, PoseEstimate, register
from service.estimators import base as _base
from service.estimators.base import EstimatorParams
from service.geometry import axis_angle_to_matrix, make_pose

NAME = "oracle-test"

try:  # the built-in estimators may be missing or mid-edit; the oracle must not depend on them
    _base._load_builtin()
except Exception:  # noqa: BLE001
    _base._load_builtin = lambda: None


def image_key(image: np.ndarray) -> str:
    a = np.ascontiguousarray(image)
    return hashlib.sha1(str(a.shape).encode() + a.tobytes()).hexdigest()


def _rotated(pose: np.ndarray, deg: float) -> np.ndarray:
    axis = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    R = axis_angle_to_matrix(axis * np.radians(deg))
    return make_pose(pose[:, :3] @ R, pose[:, 3])  # rotate in the object frame about its origin


class OracleOptions(EstimatorParams):
    gt_map: dict[str, list[list[float]]] = {}
    gt_file: str | None = None
    noise_deg: float = 0.0
    fail_every: int = Field(0, ge=0)
    stage_noise_deg: list[float] = []


@register(NAME)
class OracleEstimator(Estimator):
    Options = OracleOptions

    def __init__(self, support, options=None) -> None:
        super().__init__(support, options)
        p = self.params
        gt = dict(p.gt_map)
        if p.gt_file:
            with open(p.gt_file) as f:
                gt.update(json.load(f))
        self.gt = {k: np.asarray(v, float) for k, v in gt.items()}
        self.noise = p.noise_deg
        self.fail_every = p.fail_every
        self.stage_noise = list(p.stage_noise_deg)
        self.calls = 0

    def estimate(self, image: np.ndarray, K: np.ndarray) -> PoseEstimate:
        self.calls += 1
        gt = self.gt.get(image_key(image))
        if gt is None or (self.fail_every and self.calls % self.fail_every == 0):
            return PoseEstimate(pose=None, score=0.0)
        stages = [_rotated(gt, d) for d in self.stage_noise]
        return PoseEstimate(pose=_rotated(gt, self.noise), score=1.0, stage_poses=stages)
