"""LighterGlue matching of XFeat features on onnxruntime (the graph from
`model_export.lighterglue_export`).

`LighterGlue.match(f0, f1, size0, size1)` runs the exported LightGlue layers
(all 6, no early stopping or point pruning) on two images' keypoints and
descriptors and returns the mutual-argmax matches of the log assignment above
`min_score`, as kornia's `filter_matches` does.  Sizes are (width, height) in
pixels of the images the keypoints are in; the graph normalises the keypoints
with them as LightGlue does.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from .xfeat import Features

MODELS = Path(__file__).resolve().parents[1] / "models"
ONNX_NAME = "lighterglue.onnx"
MANIFEST_NAME = "lighterglue.json"


def filter_matches(log_assignment: np.ndarray, min_score: float) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) index pairs and (K,) scores of an (N + 1, M + 1) log assignment: pairs that are
    each other's argmax over the (N, M) block with exp(score) > `min_score` (kornia's
    `filter_matches`, image-0 side)."""
    s = log_assignment[:-1, :-1]
    n, m = s.shape
    if n == 0 or m == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    m0 = np.argmax(s, 1)
    m1 = np.argmax(s, 0)
    rows = np.arange(n)
    score = np.exp(s[rows, m0])
    keep = (m1[m0] == rows) & (score > min_score)
    return np.stack([rows[keep], m0[keep]], 1).astype(np.int64), score[keep].astype(np.float32)


class LighterGlue:
    """One onnxruntime session of the exported LighterGlue graph."""

    def __init__(self, models_dir: str | Path = MODELS, *, threads: int | None = None,
                 spinning: bool = False) -> None:
        models_dir = Path(models_dir)
        self.record = json.loads((models_dir / MANIFEST_NAME).read_text())
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.enable_cpu_mem_arena = False
        so.inter_op_num_threads = 1
        if threads:
            so.intra_op_num_threads = int(threads)
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
        self.session = ort.InferenceSession(str(models_dir / ONNX_NAME), so,
                                            providers=["CPUExecutionProvider"])

    @property
    def fingerprint(self) -> str:
        return str(self.record["sha256"])

    def log_assignment(self, kpts0: np.ndarray, desc0: np.ndarray, kpts1: np.ndarray,
                       desc1: np.ndarray, size0, size1) -> np.ndarray:
        """(N + 1, M + 1) log assignment of keypoints (x, y pixels) and unit descriptors of two
        images of sizes (width, height)."""
        def side(k, d, size):
            return (np.ascontiguousarray(np.asarray(k, np.float32).reshape(1, -1, 2)),
                    np.ascontiguousarray(np.asarray(d, np.float32).reshape(1, len(k), -1)),
                    np.asarray(size, np.float32).reshape(1, 2))

        k0, d0, s0 = side(kpts0, desc0, size0)
        k1, d1, s1 = side(kpts1, desc1, size1)
        (out,) = self.session.run(None, {"kpts0": k0, "desc0": d0, "kpts1": k1, "desc1": d1,
                                         "size0": s0, "size1": s1})
        return out[0]

    def match(self, f0: Features, f1: Features, size0, size1,
              min_score: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
        """(K, 2) indices (into f0, f1) of the matches and their (K,) scores; sizes are the
        (width, height) of the images the features were extracted from."""
        if len(f0) == 0 or len(f1) == 0:
            return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
        la = self.log_assignment(f0.keypoints, f0.descriptors, f1.keypoints, f1.descriptors,
                                 size0, size1)
        return filter_matches(la, min_score)
