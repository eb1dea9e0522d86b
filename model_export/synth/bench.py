"""Throughput benchmark of the synthetic data engine.

    python -m model_export.synth.bench [--seconds 5] [--workers 2] [--modules detector,...]

Prints renders/s of the numba rasteriser (a textured ~4k-face mesh filling a 128² and a
512² frame, four lights with specular, full shading) and samples/s of each generator in
one process and in `--workers` processes (disjoint index blocks, like DataLoader
workers).  Sample rates include the amortised cost of new objects and their support sets
(one per `group_size` samples).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np

from service.geometry import crop_intrinsics, look_at_pose, object_crop

from .augment import random_lights
from .dataset import worker_indices
from .objects import procedural_object
from .raster import warm_up
from .render import Instance, render
from .samples import MODULES, SynthConfig, make_generator


def bench_render(size: int, seconds: float = 2.0) -> tuple[float, int]:
    obj = procedural_object(3, family="superquadric")
    mesh = obj.mesh
    pose = look_at_pose(np.array([2.0, -3.0, 1.5]))
    K = object_crop(crop_intrinsics(1.0, size), pose, size=size).K  # sphere spans 0.95*size
    lights = random_lights(np.random.default_rng(0))
    inst = [Instance(mesh, pose)]
    render(K, (size, size), inst, lights)
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        render(K, (size, size), inst, lights)
        n += 1
    return (n / (time.perf_counter() - t0), n / (time.process_time() - c0), mesh.n_faces,
            len(lights.directions))


def _run_generator(args) -> tuple[int, float]:
    module, seed, seconds, wid, nw, start, block = args
    gen = make_generator(module, seed, SynthConfig())
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    for i in worker_indices(start, None, wid, nw, block):
        gen(i)
        n += 1
        if time.perf_counter() - t0 >= seconds:
            break
    return n, time.process_time() - c0


def bench_samples(module: str, seconds: float, workers: int = 1,
                  seed: int = 0) -> tuple[float, float]:
    """(samples per wall second, samples per CPU second of the generating processes)."""
    block = SynthConfig().group_size
    start = 1000 * block  # fresh groups: support-set generation is included
    t0 = time.perf_counter()
    if workers <= 1:
        results = [_run_generator((module, seed, seconds, 0, 1, start, block))]
    else:
        ctx = mp.get_context("fork")
        with ctx.Pool(workers) as pool:
            results = pool.map(_run_generator, [(module, seed, seconds, w, workers, start, block)
                                                for w in range(workers)])
    wall = time.perf_counter() - t0
    n = sum(r[0] for r in results)
    return n / wall, n / max(sum(r[1] for r in results), 1e-9)


def main() -> None:
    ap = argparse.ArgumentParser(description="synthetic data throughput")
    ap.add_argument("--seconds", type=float, default=5.0, help="per measurement")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--modules", default=",".join(MODULES))
    a = ap.parse_args()
    t0 = time.perf_counter()
    warm_up()
    print(f"numba kernels ready in {time.perf_counter() - t0:.1f} s (cached after the first run)")
    print(f"cpu cores visible: {mp.cpu_count()}; rates per wall second "
          "(per CPU second of the measuring processes in brackets)")
    for size in (128, 512):
        rate, cpu_rate, faces, n_lights = bench_render(size, min(a.seconds, 3.0))
        print(f"render {size}x{size}, {faces} faces, textured, {n_lights} lights: {rate:7.0f} "
              f"renders/s ({cpu_rate:.0f})")
    for m in a.modules.split(","):
        make_generator(m, 0)(0)  # load caches/compile before timing
        r1, c1 = bench_samples(m, a.seconds, 1)
        rn, cn = bench_samples(m, a.seconds, a.workers)
        print(f"{m:9s} samples/s: {r1:6.1f} ({c1:.1f}) in 1 process, {rn:6.1f} ({cn:.1f}) "
              f"with {a.workers} workers")


if __name__ == "__main__":
    main()
