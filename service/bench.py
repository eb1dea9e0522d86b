"""Latency, memory and throughput of the estimators on LM-O queries (a benchmark, not a test).

    python -m service.bench --profiles cascade --shots 32 --json docs/bench_cascade.json
    python -m service.bench --json docs/bench.json      # every profile

Every onnxruntime profile runs in a child process that never imports torch, so
its peak RSS is what a serving worker needs.  From a checkout with the `train` extra,
PyTorch eager runs the same pipeline (same support preparation, same NumPy
orchestration) in another child (`model_export.bench_torch`), giving the ONNX-over-torch
latency ratio, and the refiner's achieved GFLOP/s (convolutions and matmuls counted by
torch's FLOP counter over the refiner phase: candidate and support crop features plus
every stage) is set against a large float32 matrix multiply timed here in the same run.

The "paper" profile uses the paper architecture (volumes 16³/32³/64³, 16/8/4
bins).  No paper-profile weights are trained on this machine, so unless
`--paper-model-dir` names an export, a freshly initialised paper model is
exported to a temporary directory: its numbers are timing only (latency does
not depend on weight values), never accuracy.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .cascade.manifest import model_dir as default_model_dir
from .estimators import EstimatorOptions, build_estimator
from .evaluate import peak_rss_mb
from .support import read_image

_SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"

# name -> (model: "shipped" | "paper", K, cascade options)
PROFILES: dict[str, tuple[str, int, dict]] = {
    "paper": ("paper", 3, {}),
    "paper-k1": ("paper", 1, {}),
    "shipped": ("shipped", 3, {}),
    "shipped-k1": ("shipped", 1, {}),
    "shipped-rank-initial": ("shipped", 3, {"rank": "initial"}),  # best of K unranked
    "fast": ("shipped", 1, {"detect_max_sides": [256], "box_search": []}),
    # nearest-view's detection and retrieval, then the learned refiner, stage 1 turning only
    "hybrid": ("shipped", 3, {"init": "template", "rotation_only_stages": [1]}),
    "shipped-spinning": ("shipped", 3, {"spinning": True}),
    "shipped-arena": ("shipped", 3, {"arena": True}),
    "paper-arena": ("paper", 3, {"arena": True}),
    # the default estimator: XFeat, the sparse model, the PnP and featuremetric stages
    "cascade": ("shipped", 3, {"estimator": "cascade"}),
    # the same with its independent steps one after the other instead of on two threads
    "cascade-serial": ("shipped", 3, {"estimator": "cascade", "parallel": 1}),
}
# "initialiser": an init="template" profile's nearest-view phases (its template_* timings)
# the learned profiles' phases, then the default cascade's (proposals, hypotheses, stages)
STAGES = ("initialiser", "detector", "box_search", "selector", "refiner", "detect",
          "hypotheses", "refine", "total")


def _queries(root: Path, obj: int, shots: int, n: int):
    from .datasets import bop

    task = bop.prepare_task(root, 2, obj, shots, limit=n)
    return task.support, [(read_image(a.image_path), a.K) for a in task.queries]


def _percentiles(values: list[float]) -> dict:
    a = np.asarray(values, float)
    return {"p50_ms": round(float(np.percentile(a, 50)), 1),
            "p95_ms": round(float(np.percentile(a, 95)), 1)}


def time_estimator(name: str, support, queries, k: int, extra: dict, warmup: int):
    """Per-stage p50/p95 over the queries (after `warmup` untimed ones) and prep time;
    returns (row, estimator)."""
    t0 = time.perf_counter()
    est = build_estimator(name, support, EstimatorOptions(top_k=k, extra=dict(extra)))
    prep_ms = (time.perf_counter() - t0) * 1000
    for img, K in queries[:warmup]:
        est.estimate(img, K)
    per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
    for img, K in queries[warmup:]:
        t = est.estimate(img, K).timing_ms
        t["initialiser"] = sum(v for key, v in t.items() if key.startswith("template_"))
        for s in STAGES:
            per_stage[s].append(t.get(s, 0.0))
    out = {s: _percentiles(v) for s, v in per_stage.items()}
    row = {"k": k, **out["total"], "stages": out, "prepare_support_ms": round(prep_ms, 1),
           "queries": len(queries) - warmup}
    return row, est


def gemm_gflops(n: int = 2048, repeats: int = 5) -> float:
    a = np.random.default_rng(0).standard_normal((n, n), dtype=np.float32)
    b = a.T.copy()
    a @ b
    best = min(_timed(lambda: a @ b) for _ in range(repeats))
    return 2 * n**3 / best / 1e9


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


# ---------------------------------------------------------------- onnxruntime child
def child(args) -> None:
    """Time one ONNX profile in this fresh process; prints one JSON line with its peak RSS."""
    os.environ["CAS6D_MODEL_DIR"] = args.model_dir
    support, queries = _queries(args.root, args.object, args.shots, args.queries + args.warmup)
    _, k, opts = PROFILES[args.profiles]
    opts = dict(opts)
    name = opts.pop("estimator", "learned-cascade")
    row, _ = time_estimator(name, support, queries, k, {"threads": args.threads, **opts},
                            args.warmup)
    row["peak_rss_mb"] = round(peak_rss_mb(), 1)
    row["torch_imported"] = "torch" in sys.modules
    print("BENCH " + json.dumps(row), flush=True)


def _query_args(args) -> list[str]:
    return ["--queries", str(args.queries), "--warmup", str(args.warmup), "--object",
            str(args.object), "--shots", str(args.shots), "--root", str(args.root),
            "--threads", str(args.threads)]


def _bench_line(cmd: list[str]):
    """Run a benchmark child and return the JSON of its last `BENCH ` line."""
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("BENCH ")]
    if res.returncode or not lines:
        raise RuntimeError(f"benchmark child failed ({res.returncode}):\n{res.stderr[-3000:]}")
    return json.loads(lines[-1][6:])


def run_child(model: str, profile: str, args) -> dict:
    return _bench_line([sys.executable, "-m", "service.bench", "--child", "--model-dir", model,
                        "--profiles", profile, *_query_args(args)])


# ---------------------------------------------------------------- torch side
def _has_torch_side() -> bool:
    """Whether this is a checkout with the training side (`model_export` and torch)."""
    return all(importlib.util.find_spec(m) is not None for m in ("model_export", "torch"))


def paper_export(out: Path) -> Path:
    """A freshly initialised paper-profile model exported for timing (not for accuracy), by
    `model_export.bench_torch` in a child process."""
    subprocess.run([sys.executable, "-m", "model_export.bench_torch", "paper-export",
                    str(out)], check=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=_SHARED)
    ap.add_argument("--object", type=int, default=1)
    ap.add_argument("--shots", type=int, default=16)
    ap.add_argument("--queries", type=int, default=20, help="timed queries per profile")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--model-dir", default=str(default_model_dir()))
    ap.add_argument("--paper-model-dir", default=None)
    ap.add_argument("--checkpoint", default=None,
                    help="torch checkpoint of the shipped model (default: model_export/weights)")
    ap.add_argument("--profiles", default=",".join(PROFILES))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args)
        return 0

    names = args.profiles.split(",")
    result: dict = {"machine": {"cpus": os.cpu_count(), "threads": args.threads},
                    "queries": args.queries, "object": args.object, "shots": args.shots}
    result["gemm_gflops_per_s"] = round(gemm_gflops(), 1)
    with tempfile.TemporaryDirectory() as tmp:
        by_model = {"shipped": args.model_dir, "paper": args.paper_model_dir}
        if any(PROFILES[n][0] == "paper" for n in names) and not by_model["paper"]:
            by_model["paper"] = str(paper_export(Path(tmp) / "paper"))
        # one fresh process per profile, so each peak RSS is that configuration's own
        profiles = {n: run_child(by_model[PROFILES[n][0]], n, args) for n in names}
    result["profiles"] = profiles
    # a serving process: the shipped model with the default runtime settings, at K = 3
    serving = profiles.get("shipped") or next(iter(profiles.values()))
    result["peak_rss_mb"] = serving["peak_rss_mb"]
    result["paper_weights"] = "untrained (timing only)" if not args.paper_model_dir else \
        args.paper_model_dir

    torch_row = _torch_side(args, result)
    if torch_row is not None:
        result["torch"] = torch_row
    _print_table(result)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
    return 0


def _torch_side(args, result: dict) -> dict | None:
    """PyTorch eager on the shipped model at K = 3, and the refiner's achieved GFLOP/s
    (`model_export.bench_torch`, in a child process); None without the training side or a
    checkpoint."""
    if not _has_torch_side():
        return None
    from .cascade import CascadeConfig

    cmd = [sys.executable, "-m", "model_export.bench_torch", "eager", *_query_args(args)]
    if args.checkpoint:
        cmd += ["--checkpoint", args.checkpoint]
    if CascadeConfig().align == "exact":
        cmd.append("--support-features")
    out = _bench_line(cmd)
    if out is None:
        print("no torch checkpoint: skipping the eager comparison", file=sys.stderr)
        return None
    row = out["row"]
    onnx = result["profiles"].get("shipped")
    if onnx:
        result["onnx_over_torch"] = round(onnx["p50_ms"] / row["p50_ms"], 3)
        flops = out["refiner_flops"]
        sec = onnx["stages"]["refiner"]["p50_ms"] / 1000
        result["refiner_gflop"] = round(flops / 1e9, 2)
        result["refiner_gflops_per_s"] = round(flops / sec / 1e9, 1)
        result["refiner_over_gemm"] = round(result["refiner_gflops_per_s"] /
                                            result["gemm_gflops_per_s"], 3)
    return row


def _print_table(r: dict) -> None:
    print(f"{'profile':<16} {'K':>2} " + " ".join(f"{s + ' p50/p95':>20}" for s in STAGES)
          + f" {'peak RSS':>10}")
    rows = dict(r["profiles"])
    if "torch" in r:
        rows["shipped/torch"] = r["torch"]
    for name, row in rows.items():
        cells = [f"{row['stages'][s]['p50_ms']:>9.0f}/{row['stages'][s]['p95_ms']:<8.0f} ms"
                 for s in STAGES]
        rss = f"{row['peak_rss_mb']:.0f} MB" if "peak_rss_mb" in row else "-"
        print(f"{name:<16} {row['k']:>2} " + " ".join(f"{c:>20}" for c in cells) + f" {rss:>10}")
    for key in ("onnx_over_torch", "peak_rss_mb", "refiner_gflop", "refiner_gflops_per_s",
                "gemm_gflops_per_s", "refiner_over_gemm"):
        if key in r:
            print(f"{key:<22} {r[key]}")


if __name__ == "__main__":
    raise SystemExit(main())
