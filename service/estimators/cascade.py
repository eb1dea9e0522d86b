"""The learned Cas6D pipeline as an estimator: onnxruntime stages (`cascade`).

`CascadeEstimator` adapts `service.cascade.CascadePipeline` to the estimator
interface for any runners; the PyTorch twin (`cascade-torch`, in
`model_export`) only swaps the runners, so both share every line here.
"""

from __future__ import annotations

import os
import threading
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..cascade import CascadeConfig, CascadePipeline, StageRunners, prepare_support
from ..cascade.manifest import load_manifest
from ..cascade.onnx_runners import OnnxRunners
from ..cascade.pipeline import Detection
from ..cascade.prepare import PreparedSupport
from .base import Candidate, Estimator, EstimatorOptions, PoseEstimate, register

MODEL_DIR = Path(__file__).resolve().parents[1] / "models"
_lock = threading.Lock()
INITS = ("learned", "template", "template_box")


def _prepared_for(prep: PreparedSupport, cfg: CascadeConfig) -> bool:
    """Whether a kept preparation's refiner maps were greyed as `cfg` asks (or not at all)."""
    return prep.grey_box_scale == cfg.refiner_grey_scale(len(prep.box_n) > 0)


def model_dir() -> Path:
    return Path(os.environ.get("CAS6D_MODEL_DIR", MODEL_DIR))


@lru_cache(maxsize=4)
def onnx_runners(path: str, threads: int | None, spinning: bool,
                 arena: bool = False) -> OnnxRunners:
    """One set of sessions per process (and per model directory / thread setting)."""
    return OnnxRunners(load_manifest(path), threads=threads, spinning=spinning,
                       cache_dir=os.environ.get("CAS6D_ORT_CACHE"), arena=arena)


class CascadeEstimator(Estimator):
    def __init__(self, support, options: EstimatorOptions | None = None):
        super().__init__(support, options)
        extra = self.options.extra
        self.runners = self.make_runners()
        base = CascadeConfig()
        cfg = CascadeConfig(
            top_k=self.options.top_k,
            stages=len(self.runners.refiner_sizes) if self.options.stages is None
            else int(self.options.stages),
            detect_max_sides=tuple(extra.get("detect_max_sides", base.detect_max_sides)),
            align=extra.get("align", base.align),
            rotations_deg=tuple(extra.get("rotations_deg", self.rotations_deg())),
            rank=extra.get("rank", base.rank),
            consensus_deg=float(extra.get("consensus_deg", base.consensus_deg)),
            rotation_only_stages=tuple(int(v) for v in extra.get(
                "rotation_only_stages", base.rotation_only_stages)),
            fixed_depth_stages=tuple(int(v) for v in extra.get(
                "fixed_depth_stages", base.fixed_depth_stages)),
            appearance_views=int(extra.get("appearance_views", base.appearance_views)),
            consensus_weights=str(extra.get("consensus_weights", base.consensus_weights)),
            box_search=tuple(tuple(float(v) for v in r)
                             for r in extra.get("box_search", base.box_search)),
            box_search_views=int(extra.get("box_search_views", base.box_search_views)),
            detect_peaks=int(extra.get("detect_peaks", base.detect_peaks)),
            trunk_weight=float(extra.get("trunk_weight", base.trunk_weight)),
            evidence_trunk_weight=float(extra.get("evidence_trunk_weight",
                                                  base.evidence_trunk_weight)),
            grey_surroundings=bool(extra.get("grey_surroundings", base.grey_surroundings)),
            grey_box_scale=float(extra.get("grey_box_scale", base.grey_box_scale)),
            depth_calibration_views=int(extra.get("depth_calibration_views",
                                                  base.depth_calibration_views)),
        )
        self.pipeline = CascadePipeline(self.runners, cfg)
        self.prepared = extra.get("prepared")
        if self.prepared is None or not _prepared_for(self.prepared, cfg):
            self.prepared = prepare_support(support, self.runners, cfg)
        self.depth_bias, self.depth_drift = 0.0, np.zeros(0)
        if cfg.depth_calibration_views and cfg.stages:
            self.depth_drift = self.pipeline.support_depth_drift(
                self.prepared, self._calibration_views(support, cfg.depth_calibration_views))
            self.depth_bias = float(np.median(self.depth_drift))
        # init="template": the classical detector + retrieval of `nearest-view` proposes the
        # K initial poses and the learned refiner takes over; init="template_box": only its
        # box (detection + local search), the learned selector picks the views on it
        # (init="learned", the default: the learned detector, check and search)
        self.init = extra.get("init", "learned")
        if self.init not in INITS:
            raise ValueError(f"option init must be one of {', '.join(map(repr, INITS))}, got "
                             f"{self.init!r}")
        self.initialiser = None
        if self.init != "learned":
            from .nearest_view import NearestViewEstimator

            self.initialiser = NearestViewEstimator(support, EstimatorOptions(
                top_k=self.options.top_k, extra=dict(extra.get("template_options", {}))))

    def _calibration_views(self, support, n: int) -> list[tuple]:
        """(index, image, K, normalised pose) of the first `n` support photos in the
        preparation's FPS order of viewing directions, so the calibration sees the object
        all round."""
        poses = support.normalised_poses()
        return [(int(i), support.views[i].image, support.views[i].K, poses[i])
                for i in self.prepared.order[:n]]

    def make_runners(self) -> StageRunners:
        raise NotImplementedError

    def rotations_deg(self) -> tuple[float, ...]:
        return CascadeConfig().rotations_deg

    def estimate(self, image: np.ndarray, K: np.ndarray) -> PoseEstimate:
        frame = self.prepared.frame
        prior = self.options.extra.get("prior_pose")
        prior_n = None if prior is None else frame.normalise_pose(np.asarray(prior, float))
        init_box, init_ms, box = None, {}, None
        if prior_n is None and self.init == "template_box":
            found = self.initialiser.locate(image, K, init_ms)
            init_ms = {f"template_{k}": v for k, v in init_ms.items()}
            if found is None:
                return PoseEstimate(None, 0.0, timing_ms=init_ms)
            sims, centre, scale = found  # score: the template's best similarity
            box = Detection(np.asarray(centre, float), float(scale),
                            float(np.clip(sims.max(), 0.0, 1.0)))
        elif prior_n is None and self.initialiser is not None:
            first = self.initialiser.estimate(image, K)
            init_ms = {f"template_{k}": v for k, v in first.timing_ms.items() if k != "total"}
            if first.pose is None:
                return PoseEstimate(None, 0.0, timing_ms=init_ms)
            init_box = first.box
            prior_n = np.stack([frame.normalise_pose(np.asarray(c.pose, float))
                                for c in first.candidates])
        out = self.pipeline.run(self.prepared, image, np.asarray(K, float),
                                top_k=self.options.top_k, stages=self.options.stages,
                                prior_pose=prior_n, box=box, depth_bias=self.depth_bias)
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


@register("cascade")
class OnnxCascadeEstimator(CascadeEstimator):
    @classmethod
    def check_ready(cls) -> None:
        """Load (and verify) the bundled models; raises with the reason when they are unusable."""
        with _lock:
            onnx_runners(str(model_dir()), None, False)

    def make_runners(self) -> StageRunners:
        threads = self.options.extra.get("threads")
        with _lock:
            return onnx_runners(str(model_dir()), threads, bool(
                self.options.extra.get("spinning", False)),
                bool(self.options.extra.get("arena", False)))

    def rotations_deg(self) -> tuple[float, ...]:
        return self.runners.manifest.rotations_deg
