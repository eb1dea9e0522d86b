"""Cascade refiner stage (design §5): feature volume -> 3D CNN -> 6 pose components.

The volume grids are computed by `service.geometry.cascade` (NumPy), so the
network only samples: query and support maps are read at the projections of
the stage cube's cells, supports are aggregated by mean and variance, and a
3D CNN reduces the volume to 4³.  Each pose component is classified into bins
over ±range and decoded by expectation (or regressed, with `head="regression"`);
a confidence logit ranks the K candidates.  With `match_sizes`, each rotation bin is also
scored directly: the supports are re-sampled with the current pose turned by that bin's
rotation and compared with the query (`match_logits`), so the stage need not discover the
direction of a misalignment from a single volume.  With `match_translation` the offset and
scale bins are scored the same way, the query re-sampled where the pose moved by each bin
would show the cube's object points (`shift_logits`).  With `similarity` the volume also
carries the query's cosine with the support mean and with each support (averaged): the
alignment cue.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .backbone import group_norm
from .config import RefinerConfig

MATCH_CHANNELS = 16


def _mean_var(sv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance over the support axis (1) of sampled support features."""
    mean = sv.mean(1)
    return mean, (sv - mean[:, None]).pow(2).mean(1)


def _cosines(q: torch.Tensor, sv: torch.Tensor, mean: torch.Tensor):
    """Query features q (K,C,...) against the support mean (K,C,...) and against each support
    sv (K,V,C,...), averaged over supports: two (K,...) cosine maps."""
    qn = F.normalize(q, dim=1, eps=1e-6)
    with_mean = (qn * F.normalize(mean, dim=1, eps=1e-6)).sum(1)
    with_each = (qn[:, None] * F.normalize(sv, dim=2, eps=1e-6)).sum(2).mean(1)
    return with_mean, with_each


def _hypothesis_scores(q: torch.Tensor, sv: torch.Tensor, bins: int) -> torch.Tensor:
    """Match scores of 3 components x `bins` hypotheses, standardised over each component's
    bins: (K*3 components, 3 scores, bins).  q (K,C,H|1,m) query samples and sv (K,V,C,H|1,m)
    support samples on the match cube, one of them varying over the H hypotheses.

    Scores per hypothesis: the cosine of the query feature with the support mean, the same
    weighted towards cells where the supports agree (the surface), and the mean cosine with
    each support; standardised, so only which bin matches best counts, not how textured the
    object is."""
    k = q.shape[0]
    mean, var = _mean_var(sv)  # (K,C,H|1,m)
    cos_mean, cos_each = _cosines(q, sv, mean)  # (K,H,m)
    var = var.sum(1)
    w = torch.exp(-var / (var.mean(-1, keepdim=True) + 1e-6))
    scores = torch.stack([cos_mean.mean(-1), (cos_mean * w).sum(-1) / (w.sum(-1) + 1e-6),
                          cos_each.mean(-1)], 1).reshape(k, 3, 3, bins)  # (K,score,c,b)
    centred = scores - scores.mean(-1, keepdim=True)
    z = centred / (centred.pow(2).mean(-1, keepdim=True).sqrt() + 1e-3)
    return z.permute(0, 2, 1, 3).reshape(k * 3, 3, bins)


def _conv3d(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, 3, stride=stride, padding=1, bias=False),
                         group_norm(cout), nn.ReLU(inplace=True))


class RefinerStage(nn.Module):
    def __init__(self, cfg: RefinerConfig, stage: int, channels: int):
        super().__init__()
        self.n = cfg.volume_sizes[stage]
        self.bins = cfg.bins[stage]
        self.regression = cfg.head == "regression"
        self.similarity = cfg.similarity
        self.match_size = cfg.match_sizes[stage] if stage < len(cfg.match_sizes) else 0
        self.matching = not self.regression and self.match_size > 0
        if self.matching:
            # 3 scores per hypothesis -> rotation-bin logits; starts preferring the best match
            # a 16-channel projection keeps the (K,V,C,H,m³) hypothesis samples small
            self.match_proj = nn.Conv2d(channels, MATCH_CHANNELS, 1, bias=False)
            self.match = nn.Conv1d(3, 1, 3, padding=1)
            with torch.no_grad():
                self.match.weight.zero_()
                self.match.weight[0, :, 1] = torch.tensor([0.5, 1.0, 0.5])
                self.match.bias.zero_()
        self.match_translation = self.matching and cfg.match_translation
        if self.match_translation:
            # starts at zero: a warm-started stage begins exactly where it was
            self.shift = nn.Conv1d(3, 1, 3, padding=1)
            with torch.no_grad():
                self.shift.weight.zero_()
                self.shift.bias.zero_()
        # 1x1x1 reduction first: at 64³ a 3x3x3 conv on 3C channels would dominate the cost.
        width = 32 if self.n <= 16 else 16
        cin = 3 * channels + (2 if self.similarity else 0)
        layers = [nn.Sequential(nn.Conv3d(cin, width, 1, bias=False),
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

    def example_grids(self, k: int, v: int) -> tuple[torch.Tensor, ...]:
        """Random grid inputs in [-1, 1] of the shapes `forward` takes for k candidates and
        v supports (tracing for export, FLOP counting)."""
        shapes = [(k, self.n**3, 2), (k, v, self.n**3, 2)]
        if self.matching:
            m = self.match_size**3
            shapes += [(k, m, 2), (k, v, 3 * self.bins, m, 2)]
        if self.match_translation:
            shapes += [(k, 3 * self.bins, self.match_size**3, 2), (k, v, self.match_size**3, 2)]
        return tuple(torch.rand(*s) * 2 - 1 for s in shapes)

    def match_features(self, query_map, support_maps):
        """The 16-channel match projections of the query (K,C,H,W) and support (K,V,C,H,W)
        maps that both matchings read, in float32 (scores differ by ~1e-2 between bins: kept
        in float32 under bf16 autocast)."""
        k, v = support_maps.shape[:2]
        return (self.match_proj(query_map).float(),
                self.match_proj(support_maps.flatten(0, 1)).float().reshape(
                    k, v, MATCH_CHANNELS, *support_maps.shape[-2:]))

    def match_logits(self, query_map, support_maps, match_query_grid, match_support_grid):
        """Rotation-bin logits (K,3,bins) from how well the supports, moved by each bin's
        rotation, agree with the query on the match cube (`_hypothesis_scores`); the maps are
        `match_features`' projections."""
        k, v = support_maps.shape[:2]
        h, m = match_support_grid.shape[2:4]
        q = F.grid_sample(query_map, match_query_grid[:, :, None], mode="bilinear",
                          padding_mode="zeros", align_corners=False)[..., 0]  # (K,C,m)
        sg = match_support_grid.reshape(k * v, h * m, 1, 2)
        sv = F.grid_sample(support_maps.flatten(0, 1), sg, mode="bilinear", padding_mode="zeros",
                           align_corners=False)[..., 0].reshape(k, v, -1, h, m)
        z = _hypothesis_scores(q[:, :, None], sv, self.bins)
        return self.match(z).reshape(k, 3, self.bins)

    def shift_logits(self, query_map, support_maps, shift_query_grid, shift_support_grid):
        """Offset- and scale-bin logits (K,3,bins) from how well the query, read where the pose
        moved by each bin would show the match cube's object points, agrees with the supports
        at those points; the maps are `match_features`' projections."""
        k, v = support_maps.shape[:2]
        h, m = shift_query_grid.shape[1:3]
        q = F.grid_sample(query_map, shift_query_grid.reshape(k, h * m, 1, 2), mode="bilinear",
                          padding_mode="zeros", align_corners=False)[..., 0].reshape(k, -1, h, m)
        sv = F.grid_sample(support_maps.flatten(0, 1), shift_support_grid.reshape(k * v, m, 1, 2),
                           mode="bilinear", padding_mode="zeros",
                           align_corners=False)[..., 0].reshape(k, v, -1, 1, m)
        z = _hypothesis_scores(q, sv, self.bins)
        return self.shift(z).reshape(k, 3, self.bins)

    def forward(self, query_map, support_maps, query_grid, support_grid,
                match_query_grid=None, match_support_grid=None,
                shift_query_grid=None, shift_support_grid=None):
        """query_map (K,C,H,W), support_maps (K,V,C,H,W), grids (K,n³,2) and (K,V,n³,2), and
        with matching (K,m³,2), (K,V,H,m³,2) [and with translation matching (K,Ht,m³,2),
        (K,V,m³,2)] -> residual (K,6), logits (K,6,bins), conf (K,)."""
        k, v = support_maps.shape[:2]
        qv = self.sample(query_map, query_grid)
        sv = self.sample(support_maps.flatten(0, 1), support_grid.flatten(0, 1))
        sv = sv.reshape(k, v, *sv.shape[1:])
        mean, var = _mean_var(sv)
        parts = [qv, mean, var]
        if self.similarity:
            parts += [c[:, None] for c in _cosines(qv, sv, mean)]
        x = self.cnn(torch.cat(parts, 1))
        x = x.flatten(1)  # the CNN ends at 4³
        h = self.mlp(x)
        conf = self.conf(h)[:, 0]
        if self.regression:
            residual = torch.tanh(self.pose(h)) * self.ranges
            return residual, residual[..., None], conf
        logits = self.pose(h).reshape(k, 6, self.bins)
        if self.matching:
            maps = self.match_features(query_map, support_maps)
            rot = logits[:, :3] + self.match_logits(*maps, match_query_grid, match_support_grid)
            shift = logits[:, 3:]
            if self.match_translation:
                shift = shift + self.shift_logits(*maps, shift_query_grid, shift_support_grid)
            logits = torch.cat([rot, shift], 1)
        residual = (logits.softmax(-1) * self.centres).sum(-1)
        return residual, logits, conf


class Refiner(nn.Module):
    """The stages of the cascade; stage s reads pyramid level s (16², 32², 64² maps)."""

    def __init__(self, cfg: RefinerConfig | None = None, channels=(64, 32, 16)):
        super().__init__()
        cfg = cfg or RefinerConfig()
        self.cfg = cfg
        self.stages = nn.ModuleList(RefinerStage(cfg, s, channels[s]) for s in range(cfg.stages))
