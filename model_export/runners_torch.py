"""PyTorch implementation of `service.cascade.StageRunners` (eager, no grad).

The evaluation's `cascade-torch` estimator and the ONNX parity tests run the
same NumPy orchestration over these runners and over onnxruntime sessions.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import torch

from service.cascade.config import refiner_matching

from .nets import Cas6D


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


class TorchRunners:
    def __init__(self, model: Cas6D):
        self.model = model.eval()
        self.refiner_sizes = tuple(model.cfg.refiner.volume_sizes)
        self.refiner_match = refiner_matching(asdict(model.cfg.refiner))
        self.detector_colour = bool(model.cfg.detector.colour)
        self.feature_outputs = model.features.output_names

    @torch.inference_mode()
    def features(self, images):
        return tuple(o.numpy() for o in self.model.features(_t(images)))

    @torch.inference_mode()
    def detect(self, query_f8, support_f8, *colour):
        return tuple(o.numpy() for o in self.model.detector(_t(query_f8), _t(support_f8),
                                                            *map(_t, colour)))

    @torch.inference_mode()
    def select(self, query_f8, support_f8, view_dirs):
        return tuple(o.numpy() for o in self.model.selector(_t(query_f8), _t(support_f8),
                                                            _t(view_dirs)))

    @torch.inference_mode()
    def refine(self, stage, query_map, support_maps, query_grid, support_grid, *match_grids):
        out = self.model.refiner.stages[stage](_t(query_map), _t(support_maps), _t(query_grid),
                                               _t(support_grid), *map(_t, match_grids))
        return tuple(o.numpy() for o in out)
