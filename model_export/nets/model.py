"""All networks of one model, with its config, saved and loaded as one checkpoint."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from .backbone import FeatureExtractor
from .config import PROFILES, ModelConfig
from .detector import Detector
from .refiner import Refiner
from .selector import Selector


class Cas6D(nn.Module):
    def __init__(self, cfg: ModelConfig = PROFILES["cpu"], pretrained: bool = True):
        super().__init__()
        self.cfg = cfg
        c8 = cfg.feature.channels[0]
        self.features = FeatureExtractor(cfg.feature, pretrained)
        self.detector = Detector(cfg.detector, c8)
        self.selector = Selector(cfg.selector, c8)
        self.refiner = Refiner(cfg.refiner, cfg.feature.channels)

    def save(self, path: str | Path, *, half: bool = False, **extra) -> None:
        """Trainable state only (the frozen trunk comes from its wheel) plus the config.
        `half` stores float tensors as float16 (the shipped checkpoint: half the bytes);
        `load` returns float32 either way, so export from the loaded model."""
        trainable = {k: (v.half() if half and v.is_floating_point() else v)
                     for k, v in self.state_dict().items()
                     if not k.startswith(("features.stem.", "features.blocks."))}
        torch.save({"config": self.cfg.to_dict(), "state": trainable, **extra}, path)

    @staticmethod
    def load(path: str | Path, map_location="cpu") -> tuple[Cas6D, dict]:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
        model = Cas6D(ModelConfig.from_dict(ckpt["config"]))
        state = {k: v.float() if v.is_floating_point() else v for k, v in ckpt["state"].items()}
        missing, unexpected = model.load_state_dict(state, strict=False)
        bad = [k for k in missing if not k.startswith(("features.stem.", "features.blocks."))]
        if bad or unexpected:
            raise ValueError(f"checkpoint mismatch: missing {bad[:5]}, unexpected {unexpected[:5]}")
        return model, ckpt
