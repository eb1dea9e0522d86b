"""XFeat keypoints and descriptors of every view (the shipped ONNX graph)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..features.xfeat import XFeat


@dataclass(frozen=True)
class ViewKeypoints:
    keypoints: np.ndarray  # (N, 2) float, input-image pixels (pixel centres at integers)
    descriptors: np.ndarray  # (N, 64) float32, unit length


def extract_keypoints(images: list[np.ndarray], top_k: int, *, masks=None,
                      xfeat: XFeat | None = None) -> list[ViewKeypoints]:
    """The `top_k` strongest XFeat keypoints of each RGB uint8 image (inside its mask when
    `masks` gives one; None entries keep the whole image)."""
    xfeat = xfeat or XFeat()
    masks = masks if masks is not None else [None] * len(images)
    out = []
    for image, mask in zip(images, masks, strict=True):
        f = xfeat.extract(image, top_k=top_k, mask=mask)
        out.append(ViewKeypoints(f.keypoints.astype(float), f.descriptors.astype(np.float32)))
    return out
