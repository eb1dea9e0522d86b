"""onnxruntime implementation of `StageRunners`: one session per exported stage.

Sessions are created once per process with explicit threading.  Spinning is
off by default: each session owns a thread pool, and the cascade runs seven
sessions back to back, so threads left spinning by one stage steal the cores
of the next (measured: 360 ms a query with spinning, 210 ms without).  The
optimised graphs are cached on disk beside a settable directory.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

from .manifest import ModelManifest


def session_options(threads: int | None, spinning: bool, cache: Path | None,
                    name: str, arena: bool = False) -> ort.SessionOptions:
    so = ort.SessionOptions()
    # Without the CPU arena, large activations go back to the allocator after each run
    # instead of staying reserved per session (the arena's power-of-two growth doubled RSS).
    so.enable_cpu_mem_arena = arena
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.inter_op_num_threads = 1
    if threads:
        so.intra_op_num_threads = int(threads)
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        so.optimized_model_filepath = str(cache / f"{name}.opt.onnx")
    return so


class OnnxRunners:
    def __init__(self, manifest: ModelManifest, *, threads: int | None = None,
                 spinning: bool = False, cache_dir: str | Path | None = None,
                 arena: bool = False):
        self.manifest = manifest
        self.refiner_sizes = manifest.refiner_sizes
        self.refiner_match = manifest.refiner_match
        cache = Path(cache_dir) if cache_dir else None
        names = ["features", "detector", "selector", *manifest.refiner_stage_names()]
        self.sessions = {}
        for n in names:
            path = manifest.stage_path(n)
            cached = cache / f"{n}.opt.onnx" if cache else None
            if cached is not None and cached.is_file() and cached.stat().st_mtime >= \
                    path.stat().st_mtime:
                src, opts = cached, session_options(threads, spinning, None, n, arena)
                opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
            else:
                src, opts = path, session_options(threads, spinning, cache, n, arena)
            self.sessions[n] = ort.InferenceSession(str(src), opts,
                                                    providers=["CPUExecutionProvider"])
        self._inputs = {n: [i.name for i in s.get_inputs()] for n, s in self.sessions.items()}
        self.detector_colour = "query_colour" in self._inputs["detector"]
        self.feature_outputs = tuple(o.name for o in self.sessions["features"].get_outputs())

    def _run(self, name: str, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
        feeds = {k: np.ascontiguousarray(a, dtype=np.float32)
                 for k, a in zip(self._inputs[name], arrays, strict=True)}
        return tuple(self.sessions[name].run(None, feeds))

    def features(self, images):
        return self._run("features", images)

    def detect(self, query_f8, support_f8, *colour):
        return self._run("detector", query_f8, support_f8, *colour)

    def select(self, query_f8, support_f8, view_dirs):
        return self._run("selector", query_f8, support_f8, view_dirs)

    def refine(self, stage, query_map, support_maps, query_grid, support_grid, *match_grids):
        return self._run(f"refiner_stage{stage + 1}", query_map, support_maps, query_grid,
                         support_grid, *match_grids)
