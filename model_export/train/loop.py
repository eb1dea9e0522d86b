"""The training loop: round-robin over modules, checkpoints with resume, CSV logs, curves.

    python -m model_export.train --out runs/cpu --steps 3000 --modules detector,selector,refiner

Every step draws one batch per module and sums their losses; the FPN layers
are shared.  `runs/<name>/last.pt` holds model + optimiser + step and is
resumed automatically; `model.pt` is the weights-only checkpoint that
evaluation and export read.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ..nets import Cas6D
from ..nets.config import PROFILES
from .data import input_format, parse_synth, torch_loader
from .objectives import OBJECTIVES


def parse(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="train Cas6D on synthetic renders")
    ap.add_argument("--out", default="runs/cpu")
    ap.add_argument("--profile", default="cpu", choices=sorted(PROFILES))
    ap.add_argument("--modules", default="detector,selector,refiner")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch", default="detector=4,selector=4,refiner=8")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--workers", type=int, default=1, help="DataLoader workers per module")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--bf16", action="store_true",
                    help="bf16 autocast (AMX CPUs: 1.6-1.8x per batch here, train.bench)")
    ap.add_argument("--refiner-fresh", type=float, default=0.5,
                    help="share of stage-2/3 training samples started from the true pose "
                         "perturbed inside that stage's range (validation always chains)")
    ap.add_argument("--refiner-loss", default="disentangled", choices=["disentangled", "joint"],
                    help="point distance per pose component, or of the full predicted pose")
    ap.add_argument("--refiner-rot-weight", type=float, default=1.0,
                    help="weight of the rotation term of the per-component point loss")
    ap.add_argument("--refiner-ce", type=float, default=None,
                    help="weight of the refiner's bin cross-entropy (default: the profile's)")
    ap.add_argument("--selector-soft-deg", type=float, default=None,
                    help="soft view targets: exp(-(angle to the query viewpoint / this)^2) "
                         "over the support views instead of a one-hot nearest view")
    ap.add_argument("--synth-refiner", default="",
                    help="SynthConfig overrides for the refiner's training stream, e.g. "
                         "'mesh_prob=0.6,plain_prob=0.15' (validation keeps the defaults)")
    ap.add_argument("--synth-detector", default="",
                    help="SynthConfig overrides for the detector's training stream, e.g. "
                         "'distractors=4:7' (busier scenes; validation keeps the defaults)")
    ap.add_argument("--freeze", default="",
                    help="sub-networks kept fixed, e.g. 'features,detector,selector' to train "
                         "the refiner alone without moving the shared FPN; 'fpn' is the "
                         "feature network but its retrieval path")
    ap.add_argument("--retrieval-head", action="store_true",
                    help="give the selector its own stride-8 top-down path (FeatureConfig."
                         "retrieval), started as a copy of the f8 path unless the --init "
                         "checkpoint has one")
    ap.add_argument("--match-translation", action="store_true",
                    help="score the refiner's offset and scale bins by matching too "
                         "(RefinerConfig.match_translation; its weights start at zero, so a "
                         "warm start begins where the --init checkpoint was)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--ckpt-every", type=int, default=100)
    ap.add_argument("--val-every", type=int, default=500)
    ap.add_argument("--val-batches", type=int, default=8)
    ap.add_argument("--init", default=None,
                    help="warm start: trainable weights from a model.pt (fresh optimiser); "
                         "tensors whose name or shape no longer match are skipped")
    ap.add_argument("--time-limit", type=float, default=math.inf, help="stop after N minutes")
    return ap.parse_args(argv)


def _batch_sizes(spec: str) -> dict[str, int]:
    return {k: int(v) for k, v in (p.split("=") for p in spec.split(","))}


def save_state(path: Path, model, opt, step: int, args) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step,
                "config": model.cfg.to_dict(), "args": vars(args)}, tmp)
    tmp.replace(path)


def warm_start(model: Cas6D, path: str) -> str:
    """Copy every tensor of a checkpoint whose name and shape still match (e.g. BatchNorm
    affine weights into GroupNorm); the rest keep their initialisation.  A conv weight that
    only gained input channels (a new volume channel) gets the old weights in its first
    channels and zeros in the new ones, so the warm-started network starts as it was."""
    state = torch.load(path, map_location="cpu", weights_only=False)["state"]
    own = model.state_dict()
    ok = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    grown = {}
    for k, v in state.items():
        w = own.get(k)
        if (k not in ok and w is not None and w.dim() == v.dim() >= 2 and w.shape[0] == v.shape[0]
                and w.shape[2:] == v.shape[2:] and w.shape[1] > v.shape[1]):
            grown[k] = torch.zeros_like(w)
            grown[k][:, : v.shape[1]] = v
    model.load_state_dict({**ok, **grown}, strict=False)
    skipped = len(state) - len(ok) - len(grown)
    return f"{len(ok)} tensors copied, {len(grown)} widened, {skipped} skipped"


def _has_retrieval(path: str) -> bool:
    state = torch.load(path, map_location="cpu", weights_only=False)["state"]
    return any(k.startswith("features.ret.") for k in state)


def validate(model: Cas6D, modules, args, batches: int, synth: dict | None = None) -> dict:
    """Losses on the val split's scenes, given to the networks as in training
    (`input_format` of the module's `synth` overrides; the scenes stay the defaults)."""
    synth = synth or {}
    model.eval()
    out = {}
    with torch.no_grad():
        for m in modules:
            it = iter(torch_loader(m, args.seed + 999, _batch_sizes(args.batch)[m], 0,
                                   split="val", synth=input_format(synth.get(m, {}))))
            kw = {"fresh": 0.0} if m == "refiner" else {}  # the real cascade: stages chain
            stats = [OBJECTIVES[m](model, next(it), **kw)[1] for _ in range(batches)]
            for k in stats[0]:
                out[f"val_{m}_{k}"] = float(np.mean([s[k] for s in stats]))
    model.train()
    return out


def plot_curves(csv_path: Path, png_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with csv_path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    keys = [k for k in rows[0] if k not in ("step", "time_s") and k]
    cols = 3
    nrow = math.ceil(len(keys) / cols)
    fig, axes = plt.subplots(nrow, cols, figsize=(4 * cols, 2.6 * nrow), squeeze=False)
    for ax, k in zip(axes.flat, keys, strict=False):
        pts = [(int(r["step"]), float(r[k])) for r in rows if r.get(k) not in ("", None)]
        if pts:
            ax.plot(*zip(*pts, strict=True), lw=1)
        ax.set_title(k, fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(keys):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)


def main(argv=None) -> None:
    args = parse(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    modules = [m for m in args.modules.split(",") if m]
    cfg = PROFILES[args.profile]
    if args.retrieval_head:
        cfg = replace(cfg, feature=replace(cfg.feature, retrieval=True))
    if args.match_translation:
        cfg = replace(cfg, refiner=replace(cfg.refiner, match_translation=True))
    model = Cas6D(cfg)
    for name in filter(None, args.freeze.split(",")):
        frozen = (model.features.fpn_parameters() if name == "fpn"
                  else getattr(model, name).parameters())
        for p in frozen:
            p.requires_grad_(False)
    # new zero-started layers (the translation matching's) learn at 10x the rate, so they can
    # grow to the rotation matching's scale within a short warm-started run
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    fresh = [p for n, p in named if ".shift." in n]
    groups = [{"params": [p for n, p in named if ".shift." not in n]}]
    if fresh:
        groups.append({"params": fresh, "lr": 10 * args.lr})
    opt = torch.optim.AdamW(groups, lr=args.lr, weight_decay=1e-4)
    step = 0
    last = out / "last.pt"
    if last.exists():
        ckpt = torch.load(last, map_location="cpu", weights_only=False)
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["opt"])
        step = int(ckpt["step"])
        print(f"resumed from {last} at step {step}", flush=True)
    elif args.init:
        print(f"initialised from {args.init}: {warm_start(model, args.init)}", flush=True)
        if args.retrieval_head and not _has_retrieval(args.init):
            model.features.init_retrieval_from_fpn()
            print("retrieval path copied from the f8 path", flush=True)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 200) * 0.5 * (1 + math.cos(math.pi * min(
            s / max(args.steps, 1), 1.0))), last_epoch=step - 1)
    sizes = _batch_sizes(args.batch)
    synth = {"refiner": parse_synth(args.synth_refiner),
             "detector": parse_synth(args.synth_detector)}
    loaders = {m: iter(torch_loader(m, args.seed, sizes[m], args.workers,
                                    start=step * sizes[m], synth=synth.get(m))) for m in modules}
    log_path = out / "log.csv"
    fields = ["step", "time_s", "lr"] + [f"{m}_{k}" for m in modules for k in _metric_keys(m)] + \
        [f"val_{m}_{k}" for m in modules for k in _metric_keys(m)]
    new_log = not log_path.exists()
    log_f = log_path.open("a", newline="")
    writer = csv.DictWriter(log_f, fieldnames=fields, extrasaction="ignore")
    if new_log:
        writer.writeheader()
    t0 = time.time()
    model.train()
    autocast = torch.autocast("cpu", dtype=torch.bfloat16) if args.bf16 else nullcontext()
    acc: dict[str, list] = {}
    train_kw = {"refiner": {"fresh": args.refiner_fresh,
                            "disentangle": args.refiner_loss == "disentangled",
                            "rot_weight": args.refiner_rot_weight, "ce_weight": args.refiner_ce},
                "selector": {"soft_deg": args.selector_soft_deg}}
    while step < args.steps and (time.time() - t0) / 60 < args.time_limit:
        opt.zero_grad(set_to_none=True)
        for m in modules:
            batch = next(loaders[m])
            with autocast:
                loss, stats = OBJECTIVES[m](model, batch, **train_kw.get(m, {}))
            loss.backward()
            for k, v in stats.items():
                acc.setdefault(f"{m}_{k}", []).append(v)
        torch.nn.utils.clip_grad_norm_([p for _, p in named], 5.0)
        opt.step()
        sched.step()
        step += 1
        row = None
        if step % args.log_every == 0:
            row = {"step": step, "time_s": round(time.time() - t0, 1),
                   "lr": opt.param_groups[0]["lr"]}
            row.update({k: float(np.mean(v)) for k, v in acc.items()})
            acc = {}
            print(json.dumps({k: round(v, 4) if isinstance(v, float) else v
                              for k, v in row.items()}), flush=True)
        if step % args.val_every == 0 or step == args.steps:
            row = row or {"step": step, "time_s": round(time.time() - t0, 1)}
            row.update(validate(model, modules, args, args.val_batches, synth))
            print("val", json.dumps({k: round(v, 4) for k, v in row.items()
                                     if k.startswith("val_")}), flush=True)
        if row is not None:
            writer.writerow(row)
            log_f.flush()
        if step % args.ckpt_every == 0 or step == args.steps:
            _checkpoint(out, model, opt, step, args, modules, t0)
    if step % args.ckpt_every and step < args.steps:  # stopped by --time-limit: keep its steps
        _checkpoint(out, model, opt, step, args, modules, t0)
    log_f.close()


def _checkpoint(out: Path, model: Cas6D, opt, step: int, args, modules, t0: float) -> None:
    """`last.pt` (to resume from), `model.pt` with its provenance, and the curves."""
    save_state(out / "last.pt", model, opt, step, args)
    model.save(out / "model.pt", provenance={
        "data": "synthetic renders (model_export.synth, train split)",
        "steps": step, "profile": args.profile, "modules": modules,
        "warm_start": args.init, "freeze": args.freeze,
        "synth_refiner": args.synth_refiner, "synth_detector": args.synth_detector,
        "selector_soft_deg": args.selector_soft_deg,
        "retrieval_head": args.retrieval_head,
        "match_translation": args.match_translation,
        "train_minutes": round((time.time() - t0) / 60, 1)})
    plot_curves(out / "log.csv", out / "curves.png")


def _metric_keys(module: str) -> list[str]:
    return {"detector": ["loss", "peak_hit"],
            "selector": ["loss", "top1", "top3", "res_err_deg", "view_err_deg",
                         "view_err_best_deg"],
            "refiner": ["loss", "s1_before", "s1_after", "s2_before", "s2_after", "s3_before",
                        "s3_after"]}[module]


if __name__ == "__main__":
    main()
