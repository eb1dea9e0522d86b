"""View retrieval without training: cell-wise feature cosine, and its fusion with the selector.

On LM-O true boxes the trained selector was no better held out than the plain cosine of
the maps it reads, while the cosine of the frozen ImageNet trunk's stride-16 map (no
synthetic training has touched it) was level or ahead; the two scores standardised over
the views and added chose the nearest support view more often than either alone.
`CascadePipeline.selector_logits` ranks views by
`fused_view_scores` when the model exports the trunk map (`t16`).
"""

from __future__ import annotations

import numpy as np


def central_disk(h: int, w: int, radius: float = 0.8) -> np.ndarray:
    """(h,w) bool: the cells whose centres lie within `radius` half-widths of the crop
    centre (the corners of a crop are background more often than object)."""
    yy, xx = np.mgrid[0:h, 0:w]
    return np.hypot((yy - (h - 1) / 2) / (h / 2), (xx - (w - 1) / 2) / (w / 2)) <= radius


def unit_channels(maps: np.ndarray, axis: int) -> np.ndarray:
    """Feature vectors scaled to unit length along `axis` (float32)."""
    m = np.asarray(maps, np.float32)
    return m / (np.linalg.norm(m, axis=axis, keepdims=True) + 1e-6)


def feature_cosine(query: np.ndarray, support: np.ndarray, radius: float = 0.8) -> np.ndarray:
    """(C,h,w) query and (N,R,C,h,w) support maps -> (N,R) mean cosine of the feature vectors
    cell by cell over the central disk (`central_disk`)."""
    return unit_cosine(unit_channels(query, 0), unit_channels(support, 2), radius)


def unit_cosine(query_unit: np.ndarray, support_unit: np.ndarray, radius: float = 0.8
                ) -> np.ndarray:
    """`feature_cosine` of maps already scaled by `unit_channels`, so that the support side
    can be scaled once per object instead of once per query crop."""
    h, w = query_unit.shape[1:]
    disk = central_disk(h, w, radius)
    return np.einsum("chw,nrchw->nr", query_unit * disk, support_unit) / disk.sum()


def standardised(x: np.ndarray) -> np.ndarray:
    """x less its mean, over its standard deviation (0 where x is constant)."""
    x = np.asarray(x, float)
    return (x - x.mean()) / (x.std() + 1e-9)


def fused_view_scores(selector_logits: np.ndarray, trunk_cosine: np.ndarray, weight: float
                      ) -> np.ndarray:
    """(N,R) selector logits and (N,R) trunk cosines -> (N,) view scores: each view's best
    logit and best cosine, standardised over the views and added with `weight` on the
    cosine.  Standardising makes the weight independent of the logits' temperature."""
    return standardised(selector_logits.max(1)) + weight * standardised(trunk_cosine.max(1))
