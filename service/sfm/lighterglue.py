"""LighterGlue matching of XFeat features on onnxruntime (the graph from
`model_export.lighterglue_export`).

The graph returns, for each point of either image, its best partner under the last
layer's assignment and, for image 0, that pair's probability; a match is a mutual
pair whose probability reaches `min_score` (LightGlue's own filter, threshold 0.1).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from ..cascade.onnx_runners import session_options

MODELS = Path(__file__).resolve().parents[1] / "models"
ONNX_NAME = "lighterglue.onnx"
MANIFEST_NAME = "lighterglue.json"


class LighterGlue:
    """One onnxruntime session of the exported LighterGlue graph."""

    def __init__(self, models_dir: str | Path = MODELS, *, threads: int | None = None) -> None:
        models_dir = Path(models_dir)
        self.record = json.loads((models_dir / MANIFEST_NAME).read_text())
        so = session_options(threads, False, None, "lighterglue")
        self.session = ort.InferenceSession(str(models_dir / ONNX_NAME), so,
                                            providers=["CPUExecutionProvider"])

    def match(self, kp0: np.ndarray, desc0: np.ndarray, size0: tuple[int, int],
              kp1: np.ndarray, desc1: np.ndarray, size1: tuple[int, int],
              min_score: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
        """(K, 2) index pairs (i in image 0, j in image 1) and their probabilities (K,);
        `size0/1` are the images' (width, height) in the keypoints' pixels."""
        if len(kp0) < 2 or len(kp1) < 2:
            return np.zeros((0, 2), np.uint32), np.zeros(0, np.float32)
        feeds = {
            "keypoints0": np.asarray(kp0, np.float32)[None],
            "descriptors0": np.asarray(desc0, np.float32)[None],
            "size0": np.asarray([size0], np.float32),
            "keypoints1": np.asarray(kp1, np.float32)[None],
            "descriptors1": np.asarray(desc1, np.float32)[None],
            "size1": np.asarray([size1], np.float32),
        }
        best0, score0, best1 = (o[0] for o in self.session.run(None, feeds))
        rows = np.arange(len(best0))
        ok = (best1[best0] == rows) & (score0 >= min_score)
        pairs = np.stack([rows[ok], best0[ok]], 1).astype(np.uint32)
        return pairs, score0[ok].astype(np.float32)
