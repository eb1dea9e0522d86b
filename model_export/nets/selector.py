"""Selector with top-K (design §4): which support view, turned by which in-plane angle.

Every (support view, rotation) pair is compared with the query crop by a small
CNN over feature products; the rotations of one view are fused into a token,
a viewpoint embedding of the support camera is added, and attention across
views lets them compete.  Outputs per view and rotation: a logit and a
residual angle in radians (added to that rotation's angle).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .config import SelectorConfig


class Selector(nn.Module):
    def __init__(self, cfg: SelectorConfig | None = None, channels: int = 64):
        super().__init__()
        cfg = cfg or SelectorConfig()
        self.cfg = cfg
        d, r = cfg.dim, len(cfg.rotations_deg)
        self.pair = nn.Sequential(
            nn.Conv2d(2 * channels, d, 3, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(d, d, 3, stride=2, padding=1), nn.ReLU(inplace=True),
        )
        self.fuse = nn.Linear(r * d, d)
        self.view_embed = nn.Sequential(nn.Linear(3, d), nn.ReLU(inplace=True), nn.Linear(d, d))
        layer = nn.TransformerEncoderLayer(d, cfg.heads, 2 * d, dropout=0.0, batch_first=True)
        self.attn = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.head = nn.Linear(2 * d, 2)  # per (view, rotation): logit, residual
        self.max_residual = math.radians(abs(cfg.rotations_deg[1] - cfg.rotations_deg[0])) / 2

    def forward(self, query_f8: torch.Tensor, support_f8: torch.Tensor, view_dirs: torch.Tensor):
        """query (B,C,h,w), supports (B,N,R,C,h,w), dirs (B,N,3) -> logits, residuals (B,N,R)."""
        b, n, r, c, h, w = support_f8.shape
        q = F.normalize(query_f8, dim=1)[:, None, None].expand(b, n, r, c, h, w)
        s = F.normalize(support_f8, dim=3)
        pair = torch.cat([q * s, (q - s).abs()], 3).reshape(b * n * r, 2 * c, h, w)
        v = self.pair(pair).mean((2, 3)).reshape(b, n, r, -1)  # (B,N,R,D)
        tokens = self.fuse(v.reshape(b, n, -1)) + self.view_embed(view_dirs)
        ctx = self.attn(tokens)  # (B,N,D)
        out = self.head(torch.cat([v, ctx[:, :, None].expand_as(v)], -1))
        return out[..., 0], torch.tanh(out[..., 1]) * self.max_residual
