"""Evaluation CLI (design §7): BOP (LM-O) and DTU, any registered estimator.

    python -m service.evaluate bop --root DIR --scene 2 --objects 1,5,12 --shots 16,32 \
        --estimator NAME [--limit N] [--top-k K] [--json FILE] [--per-query FILE]
    python -m service.evaluate dtu --root DIR --shots 16 --estimator NAME [--limit N] [--json FILE]
    python -m service.evaluate folder --root DIR --shots 16,32 --estimator NAME [--json FILE]

For each object and shot count: build the support set, build the estimator (timed),
run `estimate(image, K)` on every query and score it against the ground truth in the
user's units (mm).  A query without a pose counts as a failure and its errors as
+inf, so medians run over all queries and may be inf.  `iou50` scores the pose: the
box of the model projected under the estimated pose against the box under the true
pose (BOP `bbox_obj`).  `det_iou50` scores detection: the estimate's `box` (a square
box of the object sphere, as a centre + scale detection describes it) against the
same box under the true pose (`service.geometry.sphere_box`).

JSON output is strict: non-finite numbers are written as `null` (read them as inf).
The per-query loop lives in plain functions (`evaluate_bop_object`, `evaluate_dtu`,
`evaluate_queries`, `summarise`) so report code can call it directly.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import metrics
from .estimators import Estimator, EstimatorOptions, PoseEstimate, build_estimator
from .estimators.base import OptionsError, validate_options
from .geometry import ObjectFrame, camera_centers, grey_outside_box, project_points, sphere_box
from .support import SupportSet, read_image

_SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


@dataclass
class EvalQuery:
    name: str
    image_path: Path
    K: np.ndarray
    pose_gt: np.ndarray  # 3x4 object -> camera, user units
    box_gt: np.ndarray  # [x0, y0, x1, y1] gt detection box (compared with estimate.box)
    box_gt_model: np.ndarray | None = None  # gt box of the projected model points
    meta: dict = field(default_factory=dict)
    keep_box: np.ndarray | None = None  # when set, the photo outside this box is painted grey


@dataclass
class EvalTarget:
    points: np.ndarray  # (N, 3) model points, user units (metrics only)
    diameter: float
    symmetric: bool = False
    frame: ObjectFrame | None = None  # the support set's object frame (detection boxes)
    support_centers: np.ndarray | None = None  # (N, 3) support camera centres, user units


class Progress:
    """A dependency-free progress bar on stderr."""

    def __init__(self, total: int, label: str = "", enabled: bool = True, stream=None,
                 width: int = 30) -> None:
        self.total, self.label, self.enabled = max(int(total), 0), label, enabled
        self.stream, self.width = stream or sys.stderr, width
        self.done, self.t0, self._last, self._drawn = 0, time.perf_counter(), 0.0, -1
        self._draw(force=True)

    def update(self, n: int = 1) -> None:
        self.done += n
        self._draw(force=self.done >= self.total)

    def close(self) -> None:
        if self.enabled:
            if self._drawn != self.done:
                self._draw(force=True)
            self.stream.write("\n")
            self.stream.flush()

    def _draw(self, force: bool = False) -> None:
        now = time.perf_counter()
        if not self.enabled or (not force and now - self._last < 0.2):
            return
        self._last, self._drawn = now, self.done
        frac = self.done / self.total if self.total else 1.0
        filled = int(round(frac * self.width))
        rate = self.done / max(now - self.t0, 1e-9)
        self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (self.width - filled)}] "
                          f"{self.done}/{self.total} {rate:.1f} q/s")
        self.stream.flush()


def peak_rss_mb() -> float:
    """This process's peak resident set in MiB (VmHWM; getrusage's ru_maxrss would carry
    the parent's peak across execve)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _finite_or_inf(x: float) -> float:
    return float(x) if x is not None and math.isfinite(x) else math.inf


def _median(values) -> float:
    return float(np.median(np.asarray(values, float))) if len(values) else math.inf


def score_estimate(est: PoseEstimate | None, query: EvalQuery, target: EvalTarget) -> dict:
    """Errors of one estimate (None = the estimator failed) against one query's ground truth."""
    pose = None if est is None or est.pose is None else np.asarray(est.pose, float)
    e = metrics.pose_errors(pose, query.pose_gt, query.K, target.points, target.diameter,
                            target.symmetric)
    # pose quality: the model's projected box under the estimated vs the true pose
    gt_model = query.box_gt_model if query.box_gt_model is not None else query.box_gt
    box = None if pose is None else metrics.projected_box(query.K, pose, target.points)
    e["iou"] = 0.0 if box is None or gt_model is None else metrics.iou(box, gt_model)
    # detection quality: the estimator's own box vs the true object-sphere box
    det = None if est is None else est.box
    e["det_iou"] = (None if det is None or target.frame is None else metrics.iou(
        np.asarray(det, float).reshape(4), sphere_box(query.K, query.pose_gt,
                                                       center=target.frame.center,
                                                       diameter=target.frame.diameter)))
    e["sel_top1"], e["sel_topk"] = _selection(est, query, target)
    e["best_of_k"] = _best_of_k(est, query, target)
    stages = []
    for sp in ([] if est is None else est.stage_poses):
        se = metrics.pose_errors(None if sp is None else np.asarray(sp, float), query.pose_gt,
                                 query.K, target.points, target.diameter, target.symmetric)
        stages.append({k: se[k] for k in ("rot_err_deg", "trans_err", "proj", "add", "add01",
                                          "prj5")})
    e["stages"] = stages
    return e


def _best_of_k(est: PoseEstimate | None, query: EvalQuery, target: EvalTarget) -> dict | None:
    """The best any of the K ranked candidates reaches (success if one succeeds, the
    smallest rotation error): what a perfect best-of-K ranker would score.  None without
    candidates."""
    poses = [] if est is None else [c.pose for c in est.candidates if c.pose is not None]
    if not poses:
        return None
    errs = [metrics.pose_errors(np.asarray(p, float), query.pose_gt, query.K, target.points,
                                target.diameter, target.symmetric) for p in poses]
    return {"add01": any(e["add01"] for e in errs), "prj5": any(e["prj5"] for e in errs),
            "rot_err_deg": min(e["rot_err_deg"] for e in errs), "k": len(errs)}


def _selection(est: PoseEstimate | None, query: EvalQuery, target: EvalTarget):
    """Did the best candidate (top-1), or any of the K (top-K), come from the support view
    nearest in viewing direction to the true camera?  None when not applicable."""
    if target.support_centers is None or target.frame is None or est is None:
        return None, None
    views = [c.view_index for c in est.candidates]
    if not views or any(v is None or v < 0 for v in views):
        return None, None
    c = target.frame.center
    d = target.support_centers - c
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    g = camera_centers([query.pose_gt])[0] - c
    true = int(np.argmax(d @ (g / np.linalg.norm(g))))
    return views[0] == true, true in views


def evaluate_queries(estimator: Estimator, queries: Sequence[EvalQuery], target: EvalTarget, *,
                     progress: bool | Progress = False, label: str = "",
                     fail_fast: bool = False) -> list[dict]:
    """Run the estimator on every query; one record per query (errors inf on failure)."""
    bar = progress if isinstance(progress, Progress) else Progress(len(queries), label,
                                                                   bool(progress))
    records = []
    for q in queries:
        image = read_image(q.image_path)
        if q.keep_box is not None:
            image = grey_outside_box(image, q.keep_box)
        err = None
        t0 = time.perf_counter()
        try:
            est = estimator.estimate(image, q.K)
        except Exception as exc:  # one bad query must not end a long run
            if fail_fast:
                raise
            est, err = None, f"{type(exc).__name__}: {exc}"
        ms = (time.perf_counter() - t0) * 1000.0
        rec = {"query": q.name, **q.meta}
        rec.update(score_estimate(est, q, target))
        rec.update({
            "found": est is not None and est.pose is not None,
            "score": None if est is None else float(est.score),
            "ms": ms,
            "pose": None if est is None or est.pose is None else np.asarray(est.pose).tolist(),
            "pose_gt": np.asarray(q.pose_gt).tolist(),
            "box": None if est is None or est.box is None else np.asarray(est.box).tolist(),
            "timing_ms": {} if est is None else dict(est.timing_ms),
            "error": err,
        })
        records.append(rec)
        bar.update()
    if not isinstance(progress, Progress):
        bar.close()
    return records


def _det_iou50(records: Sequence[dict]) -> float | None:
    det = [r["det_iou"] for r in records if r.get("det_iou") is not None]
    return float(np.mean([d >= 0.5 for d in det])) if det else None


def _frac_known(records: Sequence[dict], key: str) -> float | None:
    vals = [bool(r[key]) for r in records if r.get(key) is not None]
    return float(np.mean(vals)) if vals else None


def summarise(records: Sequence[dict], **keys) -> dict:
    """One table row from per-query records; `keys` (object, shots, estimator, ...) go first."""
    n = len(records)

    def frac(k: str) -> float:
        return float(np.mean([bool(r[k]) for r in records])) if n else 0.0

    def med(k: str) -> float:
        return _median([_finite_or_inf(r[k]) for r in records])

    row = dict(keys)
    row.update({
        "n_queries": n,
        "n_found": sum(bool(r["found"]) for r in records),
        "n_errors": sum(r.get("error") is not None for r in records),
        "add01": frac("add01"),
        "prj5": frac("prj5"),
        "rot_err_median_deg": med("rot_err_deg"),
        "trans_err_median": med("trans_err"),
        "proj_median": med("proj"),
        "add_median": med("add"),
        "iou50": float(np.mean([r["iou"] >= 0.5 for r in records])) if n else 0.0,
        "iou_median": _median([r["iou"] for r in records]),
        "det_iou50": _det_iou50(records),
        "sel_top1": _frac_known(records, "sel_top1"),
        "sel_topk": _frac_known(records, "sel_topk"),
        "ms_per_query": float(np.mean([r["ms"] for r in records])) if n else 0.0,
    })
    if any(r.get("best_of_k") for r in records):  # a failed query counts as a miss
        best = [r.get("best_of_k") or {"add01": False, "prj5": False, "rot_err_deg": math.inf}
                for r in records]
        row.update({"best_of_k_add01": float(np.mean([b["add01"] for b in best])),
                    "best_of_k_prj5": float(np.mean([b["prj5"] for b in best])),
                    "best_of_k_rot_median_deg": _median([b["rot_err_deg"] for b in best])})
    n_stages = max((len(r["stages"]) for r in records), default=0)
    if n_stages:
        stages = []
        for s in range(n_stages):
            per = [r["stages"][s] if s < len(r["stages"]) else None for r in records]
            stages.append({
                "stage": s,
                "name": "init" if s == 0 else f"stage {s}",
                "rot_err_median_deg": _median([math.inf if p is None else p["rot_err_deg"]
                                               for p in per]),
                "proj_median": _median([math.inf if p is None else p["proj"] for p in per]),
                "add01": float(np.mean([p is not None and bool(p["add01"]) for p in per])),
                "prj5": float(np.mean([p is not None and bool(p["prj5"]) for p in per])),
            })
        row["stages"] = stages
    return row


def build_timed(estimator_name: str, support: SupportSet,
                options: EstimatorOptions | None = None) -> tuple[Estimator, float]:
    t0 = time.perf_counter()
    est = build_estimator(estimator_name, support, options)
    return est, (time.perf_counter() - t0) * 1000.0


def _run(estimator_name, support, queries, target, options, keys, progress, fail_fast, label):
    estimator, build_ms = build_timed(estimator_name, support, options)
    records = evaluate_queries(estimator, queries, target, progress=progress, label=label,
                               fail_fast=fail_fast)
    for r in records:
        r.update(keys)
    opts = options or EstimatorOptions()
    row = summarise(records, **keys, top_k=opts.top_k, stages_option=opts.stages,
                    build_ms=build_ms, symmetric=target.symmetric)
    return row, records


def bop_queries(task) -> tuple[list[EvalQuery], EvalTarget]:
    """EvalQuery list and metric target of a `service.datasets.bop.BopTask`."""
    queries = [EvalQuery(name=f"{a.image_id:06d}_{a.inst}", image_path=a.image_path, K=a.K,
                         pose_gt=a.pose, box_gt=a.bbox_obj, box_gt_model=a.bbox_obj,
                         meta={"image_id": a.image_id, "visib_fract": a.visib_fract})
               for a in task.queries]
    return queries, EvalTarget(task.obj.points, task.obj.diameter, task.obj.symmetric,
                               task.support.frame,
                               camera_centers([v.pose for v in task.support.views]))


def evaluate_bop_object(root, scene: int, obj_id: int, shots: int, estimator_name: str,
                        limit: int | None = None, options: EstimatorOptions | None = None, *,
                        min_visib: float = 0.7, progress: bool = False,
                        fail_fast: bool = False, skip: int = 0,
                        grey: bool = False) -> tuple[dict, list[dict]]:
    """One object of one BOP scene at one shot count -> (summary row, per-query records).
    With `grey`, each query photo is painted grey outside the object's true projected
    extent box (evidence from the scene around the object is gone)."""
    from .datasets import bop

    task = bop.prepare_task(root, scene, obj_id, shots, limit=limit, min_visib=min_visib,
                            skip=skip)
    queries, target = bop_queries(task)
    if grey:
        for q in queries:
            uv = project_points(q.K, q.pose_gt, task.support.frame.corners)
            q.keep_box = np.r_[uv.min(0), uv.max(0)]
    keys = {"dataset": "bop", "scene": int(scene), "object": int(obj_id), "shots": int(shots),
            "estimator": estimator_name}
    return _run(estimator_name, task.support, queries, target, options, keys, progress,
                fail_fast, f"obj {obj_id} {shots}-shot {estimator_name}")


def dtu_queries(scene, views) -> tuple[list[EvalQuery], EvalTarget]:
    """Queries of a scene without a mesh (DTU, a capture folder): the extent box's corners
    are the model points, the mask's box (the projected corners' without a mask) the
    detection box."""
    corners = scene.corners()
    queries = []
    for v in views:
        box_model = metrics.projected_box(v.K, v.pose, corners)
        box = v.mask_box() if v.mask_path is not None else box_model
        queries.append(EvalQuery(name=f"{v.index:06d}", image_path=v.image_path, K=v.K,
                                 pose_gt=v.pose, box_gt=box, box_gt_model=box_model,
                                 meta={"image_id": v.index}))
    return queries, EvalTarget(corners, scene.diameter, False)


def _evaluate_scene(reader, dataset: str, root, shots: int, estimator_name: str,
                    limit: int | None, options: EstimatorOptions | None, progress: bool,
                    fail_fast: bool) -> tuple[dict, list[dict]]:
    """A posed scene without a mesh read by `reader` (`datasets.dtu` or `datasets.folder`):
    support = first `shots` of its FPS order, queries = the rest."""
    scene = reader.load(root)
    sup, qviews = reader.split_support_queries(scene, shots, limit)
    support = reader.build_support_set(scene, sup)
    queries, target = dtu_queries(scene, qviews)
    target.frame = support.frame
    keys = {"dataset": dataset, "object": Path(root).name, "shots": int(shots),
            "estimator": estimator_name}
    return _run(estimator_name, support, queries, target, options, keys, progress, fail_fast,
                f"{Path(root).name} {shots}-shot {estimator_name}")


def evaluate_dtu(root, shots: int, estimator_name: str, limit: int | None = None,
                 options: EstimatorOptions | None = None, *, progress: bool = False,
                 fail_fast: bool = False) -> tuple[dict, list[dict]]:
    """DTU scan: support = first `shots` of the FPS order, queries = the rest.  Model points
    are the extent box's 8 corners (no mesh), ADD uses the sphere diameter."""
    from .datasets import dtu

    return _evaluate_scene(dtu, "dtu", root, shots, estimator_name, limit, options, progress,
                           fail_fast)


def evaluate_folder(root, shots: int, estimator_name: str, limit: int | None = None,
                    options: EstimatorOptions | None = None, *, progress: bool = False,
                    fail_fast: bool = False) -> tuple[dict, list[dict]]:
    """A posed capture folder (`service.datasets.folder`): support = first `shots` of the
    FPS order over viewing directions, queries = the rest."""
    from .datasets import folder

    return _evaluate_scene(folder, "folder", root, shots, estimator_name, limit, options,
                           progress, fail_fast)


# -- output ----------------------------------------------------------------------------------


def _fmt(x, digits: int = 2) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and not math.isfinite(x):
        return "inf" if x > 0 else ("-inf" if x < 0 else "nan")
    return f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def _pct(x) -> str:
    return _fmt(100.0 * x, 1)


def markdown_table(rows: Sequence[dict]) -> str:
    head = ["object", "shots", "estimator", "n", "ADD(S)-0.1d %", "Prj-5 %", "rot med °",
            "trans med", "proj med px", "IoU≥0.5 %", "det IoU≥0.5 %", "view top-1 %",
            "view top-K %", "ms/query", "build s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join([
            str(r["object"]), str(r["shots"]), r["estimator"], str(r["n_queries"]),
            _pct(r["add01"]), _pct(r["prj5"]), _fmt(r["rot_err_median_deg"]),
            _fmt(r["trans_err_median"], 1), _fmt(r["proj_median"]), _pct(r["iou50"]),
            "-" if r.get("det_iou50") is None else _pct(r["det_iou50"]),
            "-" if r.get("sel_top1") is None else _pct(r["sel_top1"]),
            "-" if r.get("sel_topk") is None else _pct(r["sel_topk"]),
            _fmt(r["ms_per_query"], 1), _fmt(r.get("build_ms", 0.0) / 1000.0, 2)]) + " |")
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["shots"], r["estimator"]), []).append(r)
    for (shots, name), rs in groups.items():
        if len(rs) > 1:
            lines.append("| **mean** | " + " | ".join([
                str(shots), name, str(sum(r["n_queries"] for r in rs)),
                _pct(np.mean([r["add01"] for r in rs])), _pct(np.mean([r["prj5"] for r in rs])),
                "", "", "", _pct(np.mean([r["iou50"] for r in rs])), _mean_pct(rs, "det_iou50"),
                _mean_pct(rs, "sel_top1"), _mean_pct(rs, "sel_topk"),
                _fmt(float(np.mean([r["ms_per_query"] for r in rs])), 1), ""]) + " |")
    return "\n".join(lines)


def _mean_pct(rows: Sequence[dict], key: str) -> str:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return _pct(float(np.mean(vals))) if vals else ""


def stage_table(rows: Sequence[dict]) -> str:
    """Per-stage medians for rows whose estimates carried stage poses ('' when none did)."""
    head = ["object", "shots", "estimator", "stage", "rot med °", "proj med px", "ADD(S)-0.1d %",
            "Prj-5 %"]
    lines = []
    for r in rows:
        for s in r.get("stages", []):
            lines.append("| " + " | ".join([
                str(r["object"]), str(r["shots"]), r["estimator"], s["name"],
                _fmt(s["rot_err_median_deg"]), _fmt(s["proj_median"]), _pct(s["add01"]),
                _pct(s["prj5"])]) + " |")
    if not lines:
        return ""
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head), *lines])


def to_jsonable(x):
    """Numpy -> Python; non-finite floats -> None (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, np.bool_ | bool):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    return x


# -- CLI -------------------------------------------------------------------------------------


def _ints(s: str) -> list[int]:
    return [int(v) for v in s.split(",") if v.strip()]


def _option(s: str) -> tuple[str, object]:
    if "=" not in s:
        raise argparse.ArgumentTypeError(f"--option needs KEY=VALUE, got {s!r}")
    k, v = s.split("=", 1)
    try:
        return k, json.loads(v)
    except json.JSONDecodeError:
        return k, v


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m service.evaluate", description=__doc__.split(
        "\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="dataset", required=True)

    def common(sp, default_root: Path, default_shots: str):
        sp.add_argument("--root", type=Path, default=default_root,
                        help=f"dataset folder (default {default_root})")
        sp.add_argument("--shots", type=_ints, default=_ints(default_shots),
                        help="comma-separated support-set sizes")
        sp.add_argument("--estimator", required=True,
                        help="registered estimator name(s), comma-separated")
        sp.add_argument("--limit", type=int, default=None, help="first N queries only")
        sp.add_argument("--top-k", type=int, default=3)
        sp.add_argument("--stages", type=int, default=None, help="cascade stages to run")
        sp.add_argument("--option", type=_option, action="append", default=[],
                        metavar="KEY=VALUE",
                        help="an estimator option (JSON value; docs/configuration.md)")
        sp.add_argument("--estimator-module", action="append", default=[], metavar="MODULE",
                        help="import MODULE first (registers extra estimators)")
        sp.add_argument("--json", type=Path, default=None, help="write summary rows here")
        sp.add_argument("--per-query", type=Path, default=None,
                        help="write per-query records here (JSON lines)")
        sp.add_argument("--quiet", action="store_true", help="no progress bar")
        sp.add_argument("--fail-fast", action="store_true",
                        help="re-raise estimator exceptions instead of counting failures")

    b = sub.add_parser("bop", help="BOP dataset (LM-O)")
    common(b, _SHARED / "lmo", "16,32")
    b.add_argument("--scene", type=int, default=2)
    b.add_argument("--objects", type=_ints, default=[1, 5, 12])
    b.add_argument("--min-visib", type=float, default=0.7)
    b.add_argument("--skip", type=int, default=0,
                   help="leave out the first N queries (e.g. those a setting was tuned on)")
    b.add_argument("--grey-outside", action="store_true",
                   help="paint each query grey outside the object's true projected extent box")
    d = sub.add_parser("dtu", help="DTU MVS scan (cameras.json)")
    common(d, _SHARED / "dtu_scan24", "16")
    f = sub.add_parser("folder", help="a posed capture in the support-folder format")
    common(f, _SHARED / "captures" / "mold_gold_cape", "16,32")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    for mod in args.estimator_module:
        importlib.import_module(mod)
    options = EstimatorOptions(top_k=args.top_k, stages=args.stages, extra=dict(args.option))
    names = [n.strip() for n in args.estimator.split(",") if n.strip()]
    for name in names:  # refuse unknown names and options before any work
        try:
            validate_options(name, options.extra)
        except KeyError as exc:
            parser.error(str(exc.args[0]))
        except OptionsError as exc:
            parser.error(str(exc))
    progress = not args.quiet
    rows: list[dict] = []
    per_query = open(args.per_query, "w") if args.per_query else None  # noqa: SIM115
    try:
        for name in names:
            jobs = ([(o, s) for o in args.objects for s in args.shots] if args.dataset == "bop"
                    else [(None, s) for s in args.shots])
            for obj_id, shots in jobs:
                if args.dataset == "bop":
                    row, records = evaluate_bop_object(
                        args.root, args.scene, obj_id, shots, name, args.limit, options,
                        min_visib=args.min_visib, progress=progress, fail_fast=args.fail_fast,
                        skip=args.skip, grey=args.grey_outside)
                else:
                    run = evaluate_dtu if args.dataset == "dtu" else evaluate_folder
                    row, records = run(args.root, shots, name, args.limit, options,
                                       progress=progress, fail_fast=args.fail_fast)
                # this process's peak so far: one configuration per process gives its own
                row["peak_rss_mb"] = peak_rss_mb()
                rows.append(row)
                if row["n_errors"]:
                    print(f"warning: {row['n_errors']} queries raised in the estimator "
                          f"(first: {next(r['error'] for r in records if r['error'])})",
                          file=sys.stderr)
                if per_query:
                    for r in records:
                        per_query.write(json.dumps(to_jsonable(r)) + "\n")
                    per_query.flush()
    finally:
        if per_query:
            per_query.close()
    print(markdown_table(rows))
    st = stage_table(rows)
    if st:
        print()
        print(st)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(to_jsonable(rows), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
