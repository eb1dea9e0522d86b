"""The learned Cas6D pipeline as an estimator: onnxruntime stages (`learned-cascade`).

`CascadeEstimator` adapts `service.cascade.CascadePipeline` to the estimator
interface for any runners; the PyTorch twin (`cascade-torch`, in
`model_export`) only swaps the runners, so both share every line here.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
from functools import lru_cache
from typing import IO, Literal

import numpy as np
from pydantic import Field

from ..cascade import CascadeConfig, CascadePipeline, StageRunners, prepare_support
from ..cascade.manifest import MODEL_DIR, load_manifest, model_dir
from ..cascade.onnx_runners import OnnxRunners
from ..cascade.prepare import PreparedSupport
from .base import Candidate, Estimator, EstimatorOptions, EstimatorParams, PoseEstimate, register
from .nearest_view import NearestViewEstimator, NearestViewOptions

__all__ = ["MODEL_DIR", "CascadeEstimator", "CascadeOptions", "model_dir"]
_lock = threading.Lock()


class CascadeOptions(CascadeConfig, EstimatorParams):
    """Options of the cascade: the pipeline's settings (`CascadeConfig`), defaults from the
    model where it has them, and how the initial poses and onnxruntime are set up."""

    stages: int | None = Field(
        None, ge=0, description="refiner stages to run; default: all of the model's")
    rotations_deg: tuple[float, ...] | None = Field(
        None, min_length=1,
        description="in-plane rotations the support crops are prepared at, degrees; "
                    "default: the model's")
    init: Literal["learned", "template"] = Field(
        "learned",
        description="initial poses from the learned detector, check and search (learned), "
                    "or the K candidates of nearest-view for the learned refiner (template)")
    template_options: NearestViewOptions = Field(
        default_factory=NearestViewOptions, description="options of the template initialiser")
    threads: int | None = Field(
        None, ge=1, le=256,
        description="onnxruntime threads per session; the server sets the cores divided by "
                    "the workers")
    spinning: bool = Field(False, description="let onnxruntime's idle threads spin")
    arena: bool = Field(False, description="onnxruntime's CPU memory arena")

    def config(self, model_stages: int, model_rotations: tuple[float, ...]) -> CascadeConfig:
        """The pipeline's settings, with the model's stages and rotations where unset."""
        fields = self.model_dump(include=set(CascadeConfig.model_fields))
        fields["stages"] = model_stages if self.stages is None else self.stages
        fields["rotations_deg"] = self.rotations_deg or model_rotations
        return CascadeConfig(**fields)


def _prepared_for(prep: PreparedSupport, cfg: CascadeConfig) -> bool:
    """Whether a kept preparation was made at the rotations `cfg` asks for."""
    rotations = np.radians(np.asarray(cfg.rotations_deg, float))
    return prep.rotations.shape == rotations.shape and np.allclose(prep.rotations, rotations)


@lru_cache(maxsize=4)
def onnx_runners(path: str, threads: int | None, spinning: bool,
                 arena: bool = False) -> OnnxRunners:
    """One set of sessions per process (and per model directory / thread setting)."""
    return OnnxRunners(load_manifest(path), threads=threads, spinning=spinning,
                       cache_dir=os.environ.get("CAS6D_ORT_CACHE"), arena=arena)


class CascadeEstimator(Estimator):
    Options = CascadeOptions
    params: CascadeOptions

    def __init__(self, support, options: EstimatorOptions | None = None):
        super().__init__(support, options)
        self.runners = self.make_runners()
        cfg = self.params.config(len(self.runners.refiner_sizes), self.rotations_deg())
        self.pipeline = CascadePipeline(self.runners, cfg)
        self.prepared = self.options.prepared
        if self.prepared is None or not _prepared_for(self.prepared, cfg):
            self.prepared = prepare_support(support, self.runners, cfg)
        # init="template": the classical detector + retrieval of `nearest-view` proposes the
        # K initial poses and the learned refiner takes over
        self.init = self.params.init
        self.initialiser = None
        if self.init == "template":
            self.initialiser = NearestViewEstimator(support, EstimatorOptions(
                top_k=self.options.top_k, extra=self.params.template_options))

    def make_runners(self) -> StageRunners:
        raise NotImplementedError

    def rotations_deg(self) -> tuple[float, ...]:
        return CascadeConfig().rotations_deg

    def save_prepared(self, f: IO[bytes]) -> None:
        self.prepared.save(f)

    @classmethod
    def load_prepared(cls, f: IO[bytes]) -> PreparedSupport:
        return PreparedSupport.load(f)

    def estimate(self, image: np.ndarray, K: np.ndarray) -> PoseEstimate:
        frame = self.prepared.frame
        prior = self.options.prior_pose
        prior_n = None if prior is None else np.stack([
            frame.normalise_pose(p) for p in np.asarray(prior, float).reshape(-1, 3, 4)])
        init_box, init_ms = None, {}
        if prior_n is None and self.initialiser is not None:
            first = self.initialiser.estimate(image, K)
            init_ms = {f"template_{k}": v for k, v in first.timing_ms.items() if k != "total"}
            if first.pose is None:
                return PoseEstimate(None, 0.0, timing_ms=init_ms)
            init_box = first.box
            prior_n = np.stack([frame.normalise_pose(np.asarray(c.pose, float))
                                for c in first.candidates])
        out = self.pipeline.run(self.prepared, image, np.asarray(K, float),
                                top_k=self.options.top_k, stages=self.options.stages,
                                prior_pose=prior_n)
        cands = out["candidates"]
        best = cands[0]
        det = out["detection"]
        score = best.confidence if np.isfinite(best.confidence) else (
            det.score if det is not None else 0.0)
        timing = {**init_ms, **out["timing_ms"]}
        if init_ms:
            timing["total"] = timing["total"] + sum(init_ms.values())
        return PoseEstimate(
            pose=frame.denormalise_pose(best.pose),
            score=float(score),
            box=init_box if det is None else det.box(self.pipeline.cfg.crop_size),
            candidates=[Candidate(frame.denormalise_pose(c.pose),
                                  float(c.confidence if np.isfinite(c.confidence)
                                        else c.select_logit), c.view) for c in cands],
            timing_ms=timing,
            stage_poses=[frame.denormalise_pose(p) for p in best.stage_poses],
        )


@register("learned-cascade")
class OnnxCascadeEstimator(CascadeEstimator):
    @classmethod
    def check_ready(cls) -> None:
        """Load (and verify) the bundled models; raises with the reason when they are unusable."""
        with _lock:
            onnx_runners(str(model_dir()), None, False)

    @classmethod
    def prepared_key(cls) -> str:
        """The feature network's sha256 (16 hex digits) from the model manifest: every kept
        map comes from it ("none" when the manifest cannot be read)."""
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            doc = json.loads((model_dir() / "manifest.json").read_text())
            return str(doc["files"]["features"]["sha256"])[:16]
        return "none"

    def make_runners(self) -> StageRunners:
        p = self.params
        with _lock:
            return onnx_runners(str(model_dir()), p.threads, p.spinning, p.arena)

    def rotations_deg(self) -> tuple[float, ...]:
        return self.runners.manifest.rotations_deg
