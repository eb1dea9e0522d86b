"""Seconds per training batch, per module, float32 against bf16 autocast.

    python -m model_export.train.bench --batches 3

Data time is the synthetic generator in this process; forward+backward is the
median over the batches (the first one included, so warm-up shows).
"""

from __future__ import annotations

import argparse
import time
from contextlib import nullcontext

import numpy as np
import torch

from ..nets import Cas6D
from ..nets.config import PROFILES
from .data import torch_loader
from .loop import _batch_sizes
from .objectives import OBJECTIVES


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="cpu", choices=sorted(PROFILES))
    ap.add_argument("--batch", default="detector=4,selector=4,refiner=8")
    ap.add_argument("--batches", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = Cas6D(PROFILES[args.profile]).train()
    sizes = _batch_sizes(args.batch)
    print("| module | batch | data s | float32 fwd+bwd s | bf16 fwd+bwd s | speed-up |")
    print("|---|---|---|---|---|---|")
    for m, size in sizes.items():
        it = iter(torch_loader(m, 0, size, 0))
        t = time.perf_counter()
        batches = [next(it) for _ in range(args.batches)]
        data_s = (time.perf_counter() - t) / args.batches
        med = {}
        for bf16 in (False, True):
            ctx = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else nullcontext()
            times = []
            for b in batches:
                t = time.perf_counter()
                with ctx:
                    loss, _ = OBJECTIVES[m](model, b)
                loss.backward()
                model.zero_grad(set_to_none=True)
                times.append(time.perf_counter() - t)
            med[bf16] = float(np.median(times))
        print(f"| {m} | {size} | {data_s:.2f} | {med[False]:.2f} | {med[True]:.2f} | "
              f"{med[False] / med[True]:.1f}x |", flush=True)


if __name__ == "__main__":
    main()
