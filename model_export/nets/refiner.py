"""Cascade refiner stage (design §5): feature volume -> 3D CNN -> 6 pose components.

The volume grids are computed by `service.geometry.cascade` (NumPy), so the
network only samples: query and support maps are read at the projections of
the stage cube's cells, supports are aggregated by mean and variance, and a
3D CNN reduces the volume to 4³.  Each pose component is classified into bins
over ±range and decoded by expectation (or regressed, with `head="regression"`);
a confidence logit ranks the K candidates.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .backbone import group_norm
from .config import RefinerConfig


def _conv3d(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, 3, stride=stride, padding=1, bias=False),
                         group_norm(cout), nn.ReLU(inplace=True))


class RefinerStage(nn.Module):
    def __init__(self, cfg: RefinerConfig, stage: int, channels: int):
        super().__init__()
        self.n = cfg.volume_sizes[stage]
        self.bins = cfg.bins[stage]
        self.regression = cfg.head == "regression"
        # 1x1x1 reduction first: at 64³ a 3x3x3 conv on 3C channels would dominate the cost.
        width = 32 if self.n <= 16 else 16
        layers = [nn.Sequential(nn.Conv3d(3 * channels, width, 1, bias=False),
                                group_norm(width), nn.ReLU(inplace=True))]
        n = self.n
        while n > 4:
            layers.append(_conv3d(width, min(2 * width, 64), 2))
            width, n = min(2 * width, 64), n // 2
        layers.append(_conv3d(width, width, 1))
        self.cnn = nn.Sequential(*layers)
        cin = width
        self.mlp = nn.Sequential(nn.Linear(cin * 64, 256), nn.ReLU(inplace=True))
        self.pose = nn.Linear(256, 6 if self.regression else 6 * self.bins)
        self.conf = nn.Linear(256, 1)
        ranges = torch.tensor(cfg.ranges(stage), dtype=torch.float32)
        self.register_buffer("ranges", ranges)
        self.register_buffer("centres", ranges[:, None] * torch.linspace(-1, 1, self.bins)[None])

    def sample(self, maps: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        """maps (B,C,H,W), grid (B,n³,2) -> volume (B,C,n,n,n)."""
        n = self.n
        g = grid.reshape(grid.shape[0], n * n, n, 2)
        v = F.grid_sample(maps, g, mode="bilinear", padding_mode="zeros", align_corners=False)
        return v.reshape(maps.shape[0], maps.shape[1], n, n, n)

    def forward(self, query_map, support_maps, query_grid, support_grid):
        """query_map (K,C,H,W), support_maps (K,V,C,H,W), grids (K,n³,2) and (K,V,n³,2)
        -> residual (K,6), logits (K,6,bins), confidence logit (K,)."""
        k, v = support_maps.shape[:2]
        qv = self.sample(query_map, query_grid)
        sv = self.sample(support_maps.flatten(0, 1), support_grid.flatten(0, 1))
        sv = sv.reshape(k, v, *sv.shape[1:])
        mean = sv.mean(1)
        var = (sv - mean[:, None]).pow(2).mean(1)
        x = self.cnn(torch.cat([qv, mean, var], 1))
        x = x.flatten(1)  # the CNN ends at 4³
        h = self.mlp(x)
        conf = self.conf(h)[:, 0]
        if self.regression:
            residual = torch.tanh(self.pose(h)) * self.ranges
            return residual, residual[..., None], conf
        logits = self.pose(h).reshape(k, 6, self.bins)
        residual = (logits.softmax(-1) * self.centres).sum(-1)
        return residual, logits, conf


class Refiner(nn.Module):
    """The stages of the cascade; stage s reads pyramid level s (16², 32², 64² maps)."""

    def __init__(self, cfg: RefinerConfig | None = None, channels=(64, 32, 16)):
        super().__init__()
        cfg = cfg or RefinerConfig()
        self.cfg = cfg
        self.stages = nn.ModuleList(RefinerStage(cfg, s, channels[s]) for s in range(cfg.stages))
