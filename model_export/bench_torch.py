"""The torch side of `python -m service.bench`, run by it in a child process (the runtime
never imports this package):

    python -m model_export.bench_torch paper-export OUT    # an untrained paper-profile export
    python -m model_export.bench_torch eager --checkpoint CKPT ...   # one JSON line

`eager` times the cascade on PyTorch eager runners (`cascade-torch`, K = 3) on the same LM-O
queries as the onnxruntime profiles, and counts the refiner phase's FLOPs (convolutions and
matmuls, torch's FLOP counter: candidate and support crop features plus every stage).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import torch


def refiner_flops(checkpoint: str, k: int, support_features: bool = False) -> float:
    """FLOPs of the refiner phase for K candidates: the candidates' crop features (and the
    supports' too unless they come from the per-object cache, `align="nearest"`) plus every
    stage."""
    from torch.utils.flop_counter import FlopCounterMode

    from .nets import Cas6D

    model, _ = Cas6D.load(checkpoint)
    model.eval()
    cfg = model.cfg.refiner
    v = cfg.num_supports
    with torch.inference_mode(), FlopCounterMode(display=False) as fc:
        maps = model.features(torch.rand(k * (1 + v if support_features else 1), 3, 128,
                                         128) * 255)
        for s, stage in enumerate(model.refiner.stages):
            q = maps[s][:k]
            sup = torch.rand(k, v, *q.shape[1:])
            stage(q, sup, *stage.example_grids(k, v))
    return float(fc.get_total_flops())


def paper_export(out: Path) -> Path:
    """A freshly initialised paper-profile model exported for timing (not for accuracy)."""
    from .export import export
    from .nets import Cas6D
    from .nets.config import PAPER

    torch.manual_seed(0)
    export(Cas6D(PAPER), out, provenance={"data": "none: untrained, timing only"})
    return out


def eager(args) -> dict | None:
    """The eager row and the refiner's FLOPs; None when there is no checkpoint."""
    from service.bench import _queries, time_estimator

    from . import estimator_torch as et

    torch.set_num_threads(args.threads)
    ckpt = args.checkpoint or os.environ.get("CAS6D_CHECKPOINT", et.DEFAULT_CHECKPOINT)
    if not Path(ckpt).is_file():
        return None
    support, queries = _queries(args.root, args.object, args.shots, args.queries + args.warmup)
    row, _ = time_estimator("cascade-torch", support, queries, 3, {"checkpoint": ckpt},
                            args.warmup)
    return {"row": row, "checkpoint": ckpt,
            "refiner_flops": refiner_flops(ckpt, 3, args.support_features)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    pe = sub.add_parser("paper-export")
    pe.add_argument("out", type=Path)
    ea = sub.add_parser("eager")
    ea.add_argument("--root", type=Path, required=True)
    ea.add_argument("--object", type=int, default=1)
    ea.add_argument("--shots", type=int, default=16)
    ea.add_argument("--queries", type=int, default=20)
    ea.add_argument("--warmup", type=int, default=2)
    ea.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ea.add_argument("--checkpoint", default=None)
    ea.add_argument("--support-features", action="store_true",
                    help="count the supports' crop features too (align=exact)")
    args = ap.parse_args(argv)
    if args.cmd == "paper-export":
        paper_export(args.out)
        return 0
    print("BENCH " + json.dumps(eager(args)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
