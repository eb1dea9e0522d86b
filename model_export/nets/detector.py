"""Detector (design §4): support crops as correlation kernels against the query.

Support stride-8 features are pooled to several kernel widths (one per object
size), correlated with the query as mean cosine similarity, reduced over
supports (max and mean), and a small conv head predicts, per stride-8 cell, a
heat-map logit, log2 scale and a sub-cell offset.
With `adapter`, query and support features first pass a residual block of the
detector's own (last conv zero-initialised, so a warm start begins unchanged;
no normalisation, whose statistics would differ between a crop and a photo):
it lets the detector learn a more discriminative embedding for matching while
the shared FPN stays frozen for the selector and refiner.
With `colour`, the head also reads the query's colour map (`service.colour`: how much
more likely each cell's colours are on the object than around it in the support photos),
a cue the feature correlation alone did not pick out of cluttered real scenes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import DetectorConfig


class Detector(nn.Module):
    def __init__(self, cfg: DetectorConfig | None = None, channels: int = 64):
        super().__init__()
        cfg = cfg or DetectorConfig()
        self.cfg = cfg
        self.adapter = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 1),
        ) if cfg.adapter else None
        if self.adapter is not None:
            nn.init.zeros_(self.adapter[-1].weight)
            nn.init.zeros_(self.adapter[-1].bias)
        self.proj = nn.Conv2d(channels, channels, 1)
        n_in = 2 * len(cfg.kernel_sizes) + int(cfg.colour)
        h = cfg.hidden
        self.head = nn.Sequential(
            nn.Conv2d(n_in, h, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(h, h, 3, padding=2, dilation=2), nn.ReLU(inplace=True),
            nn.Conv2d(h, h, 3, padding=1), nn.ReLU(inplace=True),
        )
        self.out = nn.Conv2d(h, 4, 1)  # heat logit, log2 scale, offset x, offset y

    def forward(self, query_f8: torch.Tensor, support_f8: torch.Tensor,
                query_colour: torch.Tensor | None = None):
        """query (1,C,h,w), supports (N,C,16,16) [, colour map (1,1,h,w) with `cfg.colour`]
        -> heat (1,h,w), log2 scale (1,h,w), offset (1,2,h,w)."""
        if self.adapter is not None:
            query_f8 = query_f8 + self.adapter(query_f8)
            support_f8 = support_f8 + self.adapter(support_f8)
        q = F.normalize(self.proj(query_f8), dim=1)
        s = self.proj(support_f8)
        maps = []
        for k in self.cfg.kernel_sizes:
            ker = F.normalize(F.adaptive_avg_pool2d(s, k), dim=1) / float(k * k)
            corr = F.conv2d(q, ker, padding=k // 2)  # (1, N, h, w), mean cosine
            maps += [corr.amax(1, keepdim=True), corr.mean(1, keepdim=True)]
        if self.cfg.colour:
            maps.append(query_colour.to(corr.dtype))
        x = self.out(self.head(torch.cat(maps, 1)))
        return x[:, 0], x[:, 1], torch.tanh(x[:, 2:4])
