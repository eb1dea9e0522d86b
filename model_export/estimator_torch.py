"""`cascade-torch`: the learned pipeline on PyTorch eager runners, for evaluation and parity.

    python -m service.evaluate bop ... --estimator cascade-torch \
        --estimator-module model_export.estimator_torch

The checkpoint comes from `CAS6D_CHECKPOINT` (default: the shipped float16 weights,
`model_export/weights/cas6d-cpu.pt`, from which `service/models` was exported).
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

from pydantic import Field

from service.estimators.base import register
from service.estimators.learned_cascade import CascadeEstimator, CascadeOptions

from .nets import Cas6D
from .runners_torch import TorchRunners

DEFAULT_CHECKPOINT = str(Path(__file__).resolve().parent / "weights" / "cas6d-cpu.pt")


@lru_cache(maxsize=2)
def torch_runners(path: str) -> TorchRunners:
    model, _ = Cas6D.load(path)
    return TorchRunners(model)


class TorchCascadeOptions(CascadeOptions):
    checkpoint: str | None = Field(
        None, description="checkpoint to load; default $CAS6D_CHECKPOINT or the shipped one")


@register("cascade-torch")
class TorchCascadeEstimator(CascadeEstimator):
    Options = TorchCascadeOptions

    def make_runners(self):
        return torch_runners(self.params.checkpoint
                             or os.environ.get("CAS6D_CHECKPOINT", DEFAULT_CHECKPOINT))

    def rotations_deg(self):
        return self.runners.model.cfg.selector.rotations_deg
