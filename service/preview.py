"""The object's gallery: support photos with the extent box and axes drawn at their poses."""

from __future__ import annotations

import cv2
import numpy as np

from .overlay import draw_overlay


def contact_sheet(images: list[np.ndarray], Ks: list[np.ndarray], poses: list[np.ndarray],
                  box_center, box_size, *, tile: int = 320, columns: int = 4,
                  labels: list[str] | None = None) -> np.ndarray:
    """RGB uint8 grid of `images` (each scaled to `tile` px wide), each with the box and the
    object axes drawn at its pose (`overlay.draw_overlay`) and its label in the corner."""
    if not images:
        raise ValueError("no images")
    tiles = []
    for i, (img, K, pose) in enumerate(zip(images, Ks, poses, strict=True)):
        drawn = draw_overlay(img, K, pose, box_center, box_size)
        s = tile / drawn.shape[1]
        drawn = cv2.resize(drawn, (tile, max(1, round(drawn.shape[0] * s))),
                           interpolation=cv2.INTER_AREA)
        if labels is not None:
            cv2.putText(drawn, labels[i][:40], (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (255, 255, 255), 2, cv2.LINE_AA)
            cv2.putText(drawn, labels[i][:40], (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(drawn)
    h = max(t.shape[0] for t in tiles)
    columns = min(columns, len(tiles))
    rows = -(-len(tiles) // columns)
    sheet = np.zeros((rows * h, columns * tile, 3), np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, columns)
        sheet[r * h:r * h + t.shape[0], c * tile:(c + 1) * tile] = t
    return sheet
