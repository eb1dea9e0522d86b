"""Export a trained Cas6D checkpoint to ONNX, one file per stage, plus `manifest.json`.

    python -m model_export.export --checkpoint runs/cas6d.pt --out service/models

Stages: the shared feature extractor (once), the detector head, the selector
and each refiner stage, with the dynamo exporter at opset 20 and dynamic
batch axes (K candidates run as one batch).  The manifest records the format
version, sha256, tensor names and shapes, normalisation, crop size, bins and
ranges, and the training provenance and evaluation numbers.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import warnings
from dataclasses import replace
from pathlib import Path

import torch

from service.cascade.manifest import FORMAT, FORMAT_VERSION, sha256
from service.geometry import CROP_SIZE

from .nets import Cas6D

OPSET = 20


def _dim(name: str, lo: int = 1, hi: int = 4096):
    return torch.export.Dim(name, min=lo, max=hi)


def detector_spec(model: Cas6D) -> tuple:
    c8 = model.cfg.feature.channels[0]
    h, w = _dim("h", 4, 512), _dim("w", 4, 512)
    args = [torch.randn(1, c8, 32, 40), torch.randn(16, c8, 16, 16)]
    names = ["query_f8", "support_f8"]
    dynamic = [{2: h, 3: w}, {0: _dim("n", 2, 128)}]
    if model.cfg.detector.colour:
        args.append(torch.rand(1, 1, 32, 40) * 2 - 1)
        names.append("query_colour")
        dynamic.append({2: h, 3: w})
    return (model.detector, tuple(args), names, ["heat", "log2_scale", "offset"],
            tuple(dynamic))


def stage_specs(model: Cas6D) -> dict:
    """name -> (module, example inputs, input names, output names, dynamic shapes)."""
    cfg = model.cfg
    c8, c4, c2 = cfg.feature.channels
    r = len(cfg.selector.rotations_deg)
    b = _dim("batch", 1, 512)
    specs = {
        "features": (model.features, (torch.rand(2, 3, 128, 128) * 255,), ["image"],
                     list(model.features.output_names),
                     ({0: b, 2: _dim("h32", 1, 128) * 32, 3: _dim("w32", 1, 128) * 32},)),
        "detector": detector_spec(model),
        "selector": (model.selector, (torch.randn(1, c8, 16, 16), torch.randn(1, 16, r, c8, 16, 16),
                                      torch.randn(1, 16, 3)),
                     ["query_f8", "support_f8", "view_dirs"], ["logits", "residual"],
                     (None, {1: _dim("views", 2, 256)}, {1: _dim("views", 2, 256)})),
    }
    size = CROP_SIZE
    v = cfg.refiner.num_supports
    for s, stage in enumerate(model.refiner.stages):
        c, hw = (c8, c4, c2)[s], size // (8, 4, 2)[s]
        k = _dim("k", 1, 64)
        args = [torch.randn(3, c, hw, hw), torch.randn(3, v, c, hw, hw),
                *stage.example_grids(3, v)]
        names = ["query_map", "support_maps", "query_grid", "support_grid"]
        if stage.matching:
            names += ["match_query_grid", "match_support_grid"]
        if stage.match_translation:
            names += ["shift_query_grid", "shift_support_grid"]
        specs[f"refiner_stage{s + 1}"] = (stage, tuple(args), names,
                                          ["residual", "logits", "confidence"],
                                          tuple({0: k} for _ in args))
    return specs


def with_trunk16(model: Cas6D) -> Cas6D:
    """The model with the frozen trunk's stride-16 map as the feature stage's last output
    (`FeatureConfig.trunk16`): no weights change, so any trained checkpoint can take it."""
    feature = replace(model.cfg.feature, trunk16=True)
    model.cfg = replace(model.cfg, feature=feature)
    model.features.cfg = feature
    return model


def export_stage(name, module, args, inputs, outputs, dynamic, out_dir: Path) -> dict:
    path = out_dir / f"{name}.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), args, str(path), dynamo=True, opset_version=OPSET,
                          input_names=inputs, output_names=outputs, dynamic_shapes=dynamic,
                          external_data=False, optimize=True, verbose=False)
    with torch.no_grad():
        outs = module(*args)
    return {
        "path": path.name, "sha256": sha256(path),
        "inputs": {n: list(a.shape) for n, a in zip(inputs, args, strict=True)},
        "outputs": {n: list(o.shape) for n, o in zip(outputs, outs, strict=True)},
        "dynamic": {n: {str(k): str(v) for k, v in (d or {}).items()}
                    for n, d in zip(inputs, dynamic, strict=True)},
    }


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def export(model: Cas6D, out_dir: str | Path, *, provenance: dict | None = None,
           evaluation: dict | None = None, model_version: str = "0") -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model.eval()
    files = {name: export_stage(name, *spec, out_dir) for name, spec in stage_specs(model).items()}
    cfg = model.cfg
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "model_version": model_version,
        "opset": OPSET, "crop_size": CROP_SIZE,
        "normalisation": {"input": "RGB float32 0..255, NCHW", "mean": list(cfg.feature.mean),
                          "std": list(cfg.feature.std), "applied": "inside features.onnx"},
        "config": cfg.to_dict(),
        "refiner_ranges": [list(cfg.refiner.ranges(s)) for s in range(cfg.refiner.stages)],
        "files": files,
        "provenance": {"commit": git_commit(), "torch": torch.__version__, **(provenance or {})},
        "evaluation": evaluation or {},
    }
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return manifest


def summarise_evaluation(rows) -> dict:
    """Evaluation-CLI rows -> the manifest's compact record (per object and shots)."""
    if isinstance(rows, dict):
        return rows
    keep = ("dataset", "split", "object", "shots", "estimator", "n_queries", "add01", "prj5",
            "det_iou50", "rot_err_median_deg", "proj_median", "ms_per_query")
    return {"command": "python -m service.report (docs/results.md)",
            "rows": [{k: r.get(k) for k in keep} for r in rows]}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", help="trained model.pt; without it, only the manifest's "
                                         "evaluation record is replaced (--evaluation)")
    ap.add_argument("--out", default="service/models")
    ap.add_argument("--evaluation", help="JSON file of evaluation rows to record")
    ap.add_argument("--model-version", default=None)
    ap.add_argument("--provenance", action="append", default=[], metavar="KEY=VALUE",
                    help="extra provenance recorded in the manifest (e.g. warm_start=...)")
    ap.add_argument("--trunk16", action="store_true",
                    help="export the frozen trunk's stride-16 map too (feature output t16), "
                         "which the service fuses with the selector to rank support views")
    ap.add_argument("--ship", default=None, metavar="PT",
                    help="also write a float16 copy of the checkpoint here (the committed torch "
                         "weights) and export from that copy, so torch and ONNX hold equal weights")
    a = ap.parse_args(argv)
    if not a.checkpoint:
        if not a.evaluation:
            ap.error("give --checkpoint (export) or --evaluation (update the manifest)")
        path = Path(a.out) / "manifest.json"
        manifest = json.loads(path.read_text())
        manifest["evaluation"] = summarise_evaluation(json.loads(Path(a.evaluation).read_text()))
        path.write_text(json.dumps(manifest, indent=1))
        return
    model, ckpt = Cas6D.load(a.checkpoint)
    if a.trunk16:
        model = with_trunk16(model)
    ckpt.setdefault("provenance", {}).update(kv.split("=", 1) for kv in a.provenance)
    if a.ship:
        extra = {k: v for k, v in ckpt.items() if k not in ("config", "state")}
        Path(a.ship).parent.mkdir(parents=True, exist_ok=True)
        model.save(a.ship, half=True, **extra)
        model, ckpt = Cas6D.load(a.ship)
    evaluation = summarise_evaluation(json.loads(Path(a.evaluation).read_text())) \
        if a.evaluation else {}
    m = export(model, a.out, provenance=ckpt.get("provenance", {}), evaluation=evaluation,
               model_version=a.model_version or ckpt.get("version", "0"))
    print(json.dumps({k: v["sha256"][:12] for k, v in m["files"].items()}, indent=1))


if __name__ == "__main__":
    main()
