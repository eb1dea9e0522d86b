"""What a checkpoint has learned, per output, on held-out synthetic objects and on LM-O.

    python -m model_export.diagnose --checkpoint runs/bf16/model.pt

Refiner: per stage and pose component (rotation, image-plane offset, log2 scale), the mean
size of the predicted residual against the true one and their correlation, on chained
validation batches; a stage that predicts ~0 for a component has not learned it; and the
median point error of the chained stages.
Rotation response: the true pose turned about each camera axis, and each stage asked to
undo it (right sign %, mean correction / turn).
Detector: on LM-O queries, how often the heat-map peak is within one stride-8 cell of the
true centre, and the predicted object size at the true cell over the true size.
Framing: on LM-O queries, the box the initial poses are built on (centre and size) against
the true one, for the detector's highest peak, the peak the selector verifies, and after
the box search.
Translation: on LM-O queries, the true pose and the true pose moved in depth or sideways,
chained through the stages: how far each stage moves it back, and how far it drifts from
the truth.
Photo edits: the depth change from the true LM-O pose when only the query photo's quality
changes (blur, sharpening, noise, JPEG, contrast).
Synthetic translation: the translation table on held-out renders, one table per render
setting (`--synth-translation`), optionally showing named meshes (`--synth-targets`).
Selector: on LM-O queries cropped at the true centre and size (so detection errors do not
count), how often its first / first three views are the support view nearest to the true
viewpoint, and the angle between the true viewpoint and the first view's; the same for an
untrained cosine of the selector's input maps and of the frozen trunk's stride-16 map, and
for the selector's view scores fused with the latter (`--fuse-weight`).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict

import numpy as np
import torch

from service.cascade import CascadeConfig, prepare_support
from service.cascade.config import refiner_matching
from service.cascade.pipeline import (
    Candidate,
    CascadePipeline,
    Detection,
    resize_for_detection,
    stack_grids,
    stage_inputs,
)
from service.cascade.prepare import rotated_crops
from service.cascade.retrieval import feature_cosine, fused_view_scores
from service.cascade.runners import selector_map
from service.datasets.bop import prepare_task
from service.geometry import (
    CROP_FILL,
    CROP_SIZE,
    ObjectFrame,
    apparent_scale,
    camera_centers,
    project_points,
)

from .nets import Cas6D
from .runners_torch import TorchRunners
from .train.data import parse_synth, synth_config, torch_loader
from .train.objectives import COMPONENTS, STRIDE, _chw, moved_pose, refiner_loss

NAMES = ("rotation", "offset", "scale")


def refiner_report(model: Cas6D, batches: int, seed: int = 999,
                   synth: dict | None = None) -> list[dict]:
    """Per stage and component: mean |predicted|, mean |true| residual and their correlation.
    `synth` overrides the validation stream's SynthConfig (e.g. only textured objects)."""
    record: list = []
    it = iter(torch_loader("refiner", seed, 8, 0, split="val", synth=synth))
    with torch.no_grad():
        stats = [refiner_loss(model, next(it), fresh=0.0, record=record)[1]
                 for _ in range(batches)]
    recs: dict[int, list] = {}
    targets: dict[int, list] = {}
    for s, pred, true in record:
        recs.setdefault(s, []).append(pred)
        targets.setdefault(s, []).append(true)
    rows = []
    for s in sorted(recs):
        pred, true = np.concatenate(recs[s]), np.concatenate(targets[s])
        for name, (lo, hi) in zip(NAMES, COMPONENTS, strict=True):
            p, t = pred[:, lo:hi].ravel(), true[:, lo:hi].ravel()
            scale = np.degrees(1.0) if name == "rotation" else 1.0
            rows.append({"stage": s + 1, "component": name,
                         "mean_abs_pred": float(np.abs(p).mean() * scale),
                         "mean_abs_true": float(np.abs(t).mean() * scale),
                         "corr": float(np.corrcoef(p, t)[0, 1]) if p.std() > 0 else 0.0})
    chained = {k: float(np.mean([st[k] for st in stats])) for k in stats[0] if k != "loss"}
    return rows, chained


def rotation_response(model: Cas6D, stage: int = 0, turn: float = 0.25, batches: int = 1,
                      seed: int = 999, synth: dict | None = None) -> dict:
    """Turn the true pose by ±`turn` rad about each stage-camera axis and ask one stage to
    undo it: the share of answers with the right sign and the mean correction over the
    turn.  A stage that ignores the supports answers every turn alike (sign 0.5, gain 0)."""
    st = model.refiner.stages[stage]
    match = refiner_matching(asdict(model.cfg.refiner))[stage]
    it = iter(torch_loader("refiner", seed, 8, 0, split="val", synth=synth))
    pred, true = [], []
    for _ in range(batches):
        b = next(it)
        n = len(b["query"])
        supports = b["supports"].reshape(-1, *b["supports"].shape[2:])
        with torch.no_grad():
            maps = model.features(torch.cat([_chw(b["query"]), _chw(supports)]))[stage]
        q_map, s_map = maps[:n], maps[n:].reshape(n, -1, *maps.shape[1:])
        for axis in range(3):
            for angle in (-turn, turn):
                r = np.zeros(6)
                r[axis] = angle
                inputs = [stage_inputs(moved_pose(b["pose_gt"][i], b["query_K"][i], r),
                                       b["query_K"][i], b["support_K"][i], b["support_poses"][i],
                                       st.n, CROP_SIZE, match) for i in range(n)]
                with torch.no_grad():
                    res = st(q_map, s_map, *[torch.from_numpy(g) for g in stack_grids(inputs)])[0]
                pred.append(res[:, axis].float().numpy())
                true.append([x.target(b["pose_gt"][i])[axis] for i, x in enumerate(inputs)])
    pred, true = np.concatenate(pred), np.concatenate(true)
    return {"stage": stage + 1, "turn": turn, "n": len(pred),
            "sign_agreement": float(np.mean(np.sign(pred) == np.sign(true))),
            "gain": float(np.mean(pred * np.sign(true)) / turn),
            "max_target_error": float(np.abs(np.abs(true) - turn).max())}


def _pipeline(model, cfg: CascadeConfig | None = None) -> tuple:
    """(runners, pipeline with `cfg`, the default settings unless given): torch runners for
    a `Cas6D` model, or the runners given (e.g. the shipped onnxruntime sessions)."""
    runners = TorchRunners(model) if isinstance(model, Cas6D) else model
    return runners, CascadePipeline(runners, cfg or CascadeConfig())


def _lmo_objects(model, root: str, objects, shots: int, limit: int, skip: int = 0,
                 cfg: CascadeConfig | None = None):
    """(object id, task, prepared support, pipeline) per LM-O object, on torch runners for a
    `Cas6D` model, or on the runners given (e.g. the shipped onnxruntime sessions); the
    queries after the first `skip` (the held-out ones with `skip` = 50), at most `limit`
    (0: all); the pipeline and preparation with `cfg` when given."""
    runners, pipe = _pipeline(model, cfg)
    for obj in objects:
        task = prepare_task(root, 2, obj, shots, limit=limit or None, skip=skip)
        yield obj, task, prepare_support(task.support, runners, pipe.cfg), pipe


def detector_report(model: Cas6D, root: str, objects, shots: int, limit: int,
                    sides=(320,), skip: int = 0) -> list[dict]:
    rows = []
    for obj, task, prep, pipe in _lmo_objects(model, root, objects, shots, limit, skip):
        for side in sides:
            near, ratio = [], []
            for q in task.queries:
                small, a = resize_for_detection(q.read_image(), side)
                heat, log2s, _ = pipe.detector_maps(prep, small)
                h = heat[0]
                c = ((q.bbox_obj[:2] + q.bbox_obj[2:]) / 2 + 0.5) * a - 0.5
                i = min(int(c[1] // STRIDE), h.shape[0] - 1)
                j = min(int(c[0] // STRIDE), h.shape[1] - 1)
                pi, pj = np.unravel_index(int(np.argmax(h)), h.shape)
                near.append(abs(pi - i) <= 1 and abs(pj - j) <= 1)
                true_px = float(np.linalg.norm(q.bbox_obj[2:] - q.bbox_obj[:2])) * a
                ratio.append(2.0 ** float(log2s[0, i, j]) * CROP_FILL * CROP_SIZE / true_px)
            rows.append({"object": obj, "side": side, "n": len(near),
                         "peak_within_1_cell": float(np.mean(near)),
                         "median_size_ratio_at_true_cell": float(np.median(ratio))})
    return rows


def _framing_errors(pipe: CascadePipeline, prep, image: np.ndarray, K: np.ndarray,
                    centre: np.ndarray, scale: float, errs: dict) -> None:
    """Append (centre error / diameter, |log2 size error|) of the highest peak, the checked
    peak and the searched box of one query to `errs`."""
    dets = pipe.detect(prep, image, pipe.cfg.detect_peaks)
    checked, selected = pipe.verify(prep, image, K, dets)
    searched = pipe.search_box(prep, image, K, checked, selected.view_score)
    for name, d in zip(("peak", "verified", "searched"), (dets[0], checked, searched),
                       strict=True):
        errs.setdefault(name, []).append((
            np.linalg.norm(d.center - centre) / (scale * CROP_FILL * CROP_SIZE),
            abs(np.log2(d.scale / scale))))


def _framing_rows(obj, errs: dict) -> list[dict]:
    rows = []
    for name, e in errs.items():
        e = np.asarray(e)
        rows.append({"object": obj, "box": name, "n": len(e),
                     "centre_within_0.1d": float(np.mean(e[:, 0] < 0.1)),
                     "median_centre_err_d": float(np.median(e[:, 0])),
                     "median_abs_log2_size_err": float(np.median(e[:, 1]))})
    return rows


def framing_report(model, root: str, objects, shots: int, limit: int,
                   skip: int = 0) -> list[dict]:
    """Centre error (object diameters) and |log2| size error of the box the initial poses are
    built on: the detector's highest peak, the verified peak, and the searched box.  `model`
    is a `Cas6D` or a set of runners."""
    rows = []
    for obj, task, prep, pipe in _lmo_objects(model, root, objects, shots, limit, skip):
        frame = task.support.frame
        errs: dict[str, list] = {}
        for q in task.queries:
            pose = frame.normalise_pose(q.pose)
            _framing_errors(pipe, prep, q.read_image(), q.K,
                            project_points(q.K, pose, np.zeros((1, 3)))[0],
                            apparent_scale(q.K, pose), errs)
        rows += _framing_rows(obj, errs)
    return rows


def _synthetic_groups(model, groups: int, per_group: int, seed: int = 999,
                      synth: dict | None = None):
    """(pipeline, prepared support, queries) per held-out synthetic object: detector
    validation scenes with their 16-view support sets (`synth` overrides their
    SynthConfig); `model` is a `Cas6D` or a set of runners."""
    from service.support import SupportSet, SupportView

    from .synth import make_generator

    runners, pipe = _pipeline(model)
    cfg = synth_config("val", synth)
    gen = make_generator("detector", seed, cfg)
    for g in range(groups):
        sup = gen.group(g).support
        views = [SupportView(img, k, p) for img, k, p in zip(sup.images, sup.K, sup.poses,
                                                             strict=True)]
        support = SupportSet(f"synthetic-{g}", ObjectFrame(np.zeros(3), 2.0, sup.up), views)
        prep = prepare_support(support, runners, pipe.cfg)
        yield pipe, prep, [gen(g * cfg.group_size + i) for i in range(per_group)]


def synthetic_framing_report(model, groups: int, per_group: int, seed: int = 999,
                             synth: dict | None = None) -> list[dict]:
    """`framing_report` on held-out synthetic objects (`_synthetic_groups`), all queries
    pooled: a check of the box search on data it was not tuned on."""
    errs: dict[str, list] = {}
    for pipe, prep, samples in _synthetic_groups(model, groups, per_group, seed, synth):
        for smp in samples:
            _framing_errors(pipe, prep, smp.image, smp.K, smp.center, smp.scale, errs)
    return _framing_rows("synthetic", errs)


def trunk_maps(model: Cas6D, images: np.ndarray, stride: int = 16, batch: int = 40
               ) -> np.ndarray:
    """(B,H,W,3) uint8 crops -> the frozen ImageNet trunk's own map at `stride` (B,C,h,w):
    features no synthetic training has touched."""
    out = []
    with torch.no_grad():
        for i in range(0, len(images), batch):
            out.append(model.features.trunk_taps(_chw(images[i:i + batch]))[stride].numpy())
    return np.concatenate(out)


def selector_report(model: Cas6D, root: str, objects, shots: int, limit: int,
                    skip: int = 0, fuse_weight: float = CascadeConfig().trunk_weight
                    ) -> list[dict]:
    """On true boxes: how near the query's viewpoint the selector's first view is, and the
    same for the view whose features are most like the query's (`feature_cosine`); for a
    torch model also for the trunk's untrained stride-16 map and for the selector's view
    scores fused with that map's cosine (`fused_view_scores`)."""
    rows = []
    trunk = isinstance(model, Cas6D)
    for obj, task, prep, pipe in _lmo_objects(model, root, objects, shots, limit, skip):
        pipe = CascadePipeline(pipe.runners, pipe.cfg.model_copy(update={"trunk_weight": 0.0}))
        frame = task.support.frame
        hits = {k: [] for k in ("top1", "top3", "err", "cos_top1", "cos_err", "trunk_top1",
                                "trunk_err", "fused_top1", "fused_top3", "fused_err")}
        if trunk:
            rot = rotated_crops(prep.crops, prep.rotations, CROP_SIZE)
            n, r = rot.shape[:2]
            sup16 = trunk_maps(model, rot.reshape(n * r, *rot.shape[2:]))
            sup16 = sup16.reshape(n, r, *sup16.shape[1:])
        for q in task.queries:
            pose = frame.normalise_pose(q.pose)
            det = Detection(project_points(q.K, pose, np.zeros((1, 3)))[0],
                            apparent_scale(q.K, pose), 1.0)
            image = q.read_image()
            maps = pipe.crop_features(image, q.K, [(det.center, det.scale)])
            selected = pipe.selector_logits(prep, maps)
            views = [c.view for c in pipe.select(prep, image, q.K, det, 3, selected)]
            by_cosine = int(np.argmax(feature_cosine(selector_map(maps)[0],
                                                     prep.selector_f8).max(1)))
            g = camera_centers([pose])[0]
            cosines = prep.view_dirs @ (g / np.linalg.norm(g))
            angles = np.degrees(np.arccos(np.clip(cosines, -1.0, 1.0)))
            true = int(np.argmax(cosines))
            hits["top1"].append(views[0] == true)
            hits["top3"].append(true in views)
            hits["cos_top1"].append(by_cosine == true)
            hits["err"].append(float(angles[views[0]]))
            hits["cos_err"].append(float(angles[by_cosine]))
            if trunk:
                q16 = trunk_maps(model, pipe._crop(image, q.K, det.center, det.scale)[None])
                tcos = feature_cosine(q16[0], sup16)
                by_trunk = int(np.argmax(tcos.max(1)))
                fused = np.argsort(-fused_view_scores(selected.logits, tcos, fuse_weight))[:3]
                hits["trunk_top1"].append(by_trunk == true)
                hits["trunk_err"].append(float(angles[by_trunk]))
                hits["fused_top1"].append(fused[0] == true)
                hits["fused_top3"].append(true in fused)
                hits["fused_err"].append(float(angles[fused[0]]))
        row = {"object": obj, "n": len(hits["top1"]), "top1": float(np.mean(hits["top1"])),
               "top3": float(np.mean(hits["top3"])),
               "median_view_err_deg": float(np.median(hits["err"])),
               "chance_top1": 1.0 / len(prep.view_dirs),
               "cosine_top1": float(np.mean(hits["cos_top1"])),
               "cosine_median_view_err_deg": float(np.median(hits["cos_err"]))}
        if trunk:
            row.update({"trunk16_cosine_top1": float(np.mean(hits["trunk_top1"])),
                        "trunk16_cosine_median_view_err_deg": float(np.median(hits["trunk_err"])),
                        "fuse_weight": fuse_weight,
                        "fused_top1": float(np.mean(hits["fused_top1"])),
                        "fused_top3": float(np.mean(hits["fused_top3"])),
                        "fused_median_view_err_deg": float(np.median(hits["fused_err"]))})
        rows.append(row)
    return rows


TRANSLATION_STARTS = (("true", 0.0, 0.0), ("depth -0.15", -0.15, 0.0),
                      ("depth +0.15", 0.15, 0.0), ("x -0.2", 0.0, -0.2), ("x +0.2", 0.0, 0.2))


def _translation_moves(pipe: CascadePipeline, prep, image: np.ndarray, K: np.ndarray,
                       truth: np.ndarray, moves: dict) -> None:
    """Chain the `TRANSLATION_STARTS` built from the true pose `truth` (normalised frame)
    through every stage and append, per start, each stage's (log2 depth change, sideways
    change in radii) from the start to `moves[start]`."""
    starts = []
    for _, ds, dx in TRANSLATION_STARTS:
        p = truth.copy()
        p[:, 3] *= 2.0 ** ds
        p[0, 3] += dx
        starts.append(p)
    cands = [Candidate(-1, 0.0, float("nan"), p, [p]) for p in starts]
    pipe.refine(prep, image, K, cands, len(pipe.runners.refiner_sizes))
    for (name, _, _), c, p in zip(TRANSLATION_STARTS, cands, starts, strict=True):
        moves.setdefault(name, []).append(
            [(log2_depth_change(s, p), (s[0, 3] / s[2, 3] - p[0, 3] / p[2, 3]) * p[2, 3])
             for s in c.stage_poses[1:]])


def _translation_rows(obj, moves: dict) -> list[dict]:
    """Per start and stage: median depth / sideways change, and for a moved start the share
    moved back with the right sign and the median correction over the move."""
    rows = []
    for name, ds, dx in TRANSLATION_STARTS:
        m = np.asarray(moves[name])  # (queries, stages, 2)
        moved, comp = (ds, 0) if ds else (dx, 1)
        for s in range(m.shape[1]):
            row = {"object": obj, "start": name, "stage": s + 1, "n": len(m),
                   "median_depth_change_log2": float(np.median(m[:, s, 0])),
                   "median_x_change_radii": float(np.median(m[:, s, 1])),
                   "right_sign": None, "gain": None}
            if moved:
                back = m[:, s, comp] * -np.sign(moved)
                row["right_sign"] = float(np.mean(back > 0))
                row["gain"] = float(np.median(back) / abs(moved))
            rows.append(row)
    return rows


def translation_response(model, root: str, objects, shots: int, limit: int,
                         skip: int = 0, cfg: CascadeConfig | None = None) -> list[dict]:
    """The refiner's translation outputs on LM-O: the true pose, and the true pose moved in
    depth (log2 ±0.15, along the ray, so the centre projects where it did) or sideways
    (±0.2 object radii along the camera's x), each chained through every stage.  Per start
    and stage: the median depth change (log2) and sideways change (radii) from the start,
    and for a moved start the share moved back with the right sign and the median
    correction over the move (1 = undone).  From the true pose any change is drift.
    `model` is a `Cas6D` or a set of runners (e.g. the shipped onnxruntime sessions); `cfg`
    the pipeline's settings."""
    rows = []
    for obj, task, prep, pipe in _lmo_objects(model, root, objects, shots, limit, skip, cfg):
        frame = task.support.frame
        moves: dict[str, list] = {}
        for q in task.queries:
            _translation_moves(pipe, prep, q.read_image(), q.K, frame.normalise_pose(q.pose),
                               moves)
        rows += _translation_rows(obj, moves)
    return rows


def synthetic_translation_response(model, groups: int, per_group: int, seed: int = 999,
                                   synth: dict | None = None, label: str = "synthetic"
                                   ) -> list[dict]:
    """`translation_response` on held-out synthetic scenes (`_synthetic_groups`), all
    queries pooled under `label`: run once per render setting (`synth`) to find which one
    the LM-O depth push follows."""
    moves: dict[str, list] = {}
    for pipe, prep, samples in _synthetic_groups(model, groups, per_group, seed, synth):
        for smp in samples:
            _translation_moves(pipe, prep, smp.image, smp.K, smp.pose, moves)
    return _translation_rows(label, moves)


def _render_over(image: np.ndarray, K: np.ndarray, pose: np.ndarray, mesh) -> np.ndarray:
    """The photo with the object painted over by a render of its mesh at its annotated pose
    (mesh and pose in the dataset's units; soft light from the camera, no camera effects)."""
    from .synth.augment import composite
    from .synth.render import Instance, Lights, render, union_box

    H, W = image.shape[:2]
    lights = Lights(np.full(3, 0.55), np.array([[0.0, -0.3, -1.0]]), np.full((1, 3), 0.5))
    r = render(K, (W, H), [Instance(mesh, np.asarray(pose, float))], lights)
    return composite(r.rgb, r.ids, image, bbox=union_box(r.bboxes))


def _outside_box_grey(image: np.ndarray, K: np.ndarray, pose: np.ndarray, obj) -> np.ndarray:
    """The photo with everything outside the convex hull of the object's projected extent
    box (BOP `box_center`/`box_size`, the extent a user uploads) set to mid-grey."""
    from service.geometry import box_corners, grey_outside

    return grey_outside(image, K, pose, box_corners(obj.box_center, obj.box_size))


# what the rendered-object table does to the support photos and to the query photos, in
# this order: "grey" (everything mid-grey), "boxed" (mid-grey outside the object's projected
# extent box; for the query at its true pose, so only the true start's rows are what a
# pipeline boxing the query at its current pose would see), "render" (the object painted
# by a render of its mesh)
RENDERED_SIDES = {"photos": ((), ()), "rendered supports": (("render",), ()),
                  "rendered queries": ((), ("render",)),
                  "both rendered": (("render",), ("render",)),
                  "both rendered on grey": (("grey", "render"), ("grey", "render")),
                  "supports boxed": (("boxed",), ()), "both boxed": (("boxed",), ("boxed",))}


def _painted(a, ops: tuple[str, ...], mesh, obj) -> np.ndarray:
    """The photo of BOP annotation `a` after the `RENDERED_SIDES` operations `ops`."""
    from service.geometry import GREY

    image = a.read_image()
    if "grey" in ops:
        image = np.full_like(image, GREY)
    if "boxed" in ops:
        image = _outside_box_grey(image, a.K, a.pose, obj)
    if "render" in ops:
        image = _render_over(image, a.K, a.pose, mesh)
    return image


def rendered_object_translation(model, root: str, objects, shots: int, limit: int,
                                skip: int = 0, sides=tuple(RENDERED_SIDES)) -> list[dict]:
    """The LM-O translation table with the object in the support photos, the query photos
    or both replaced by a render of its mesh at the annotated pose (`_render_over`):
    everything else in the photos (background, occluders, camera) stays.  A push that
    goes with rendered supports comes from the support side, one that goes with rendered
    queries from the query side; on grey, the photos' surroundings are gone too.  Rows as
    `translation_response`'s, `object` labelled "<id> <side>"."""
    from service.datasets.bop import build_support_set

    from .synth.loaders import load_ply

    runners, pipe = _pipeline(model)
    rows = []
    for obj in objects:
        task = prepare_task(root, 2, obj, shots, limit=limit or None, skip=skip)
        mesh = load_ply(f"{root}/models/obj_{obj:06d}.ply")
        frame = task.support.frame
        for side in sides:
            support_ops, query_ops = RENDERED_SIDES[side]
            support = task.support
            if support_ops:
                anns = task.support_annotations
                support = build_support_set(task.obj, anns, images={
                    a.name: _painted(a, support_ops, mesh, task.obj) for a in anns})
            prep = prepare_support(support, runners, pipe.cfg)
            moves: dict[str, list] = {}
            for q in task.queries:
                _translation_moves(pipe, prep, _painted(q, query_ops, mesh, task.obj), q.K,
                                   frame.normalise_pose(q.pose), moves)
            rows += _translation_rows(f"{obj} {side}", moves)
    return rows


def _edit_blur(img: np.ndarray, rng) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(img, (0, 0), 1.0)


def _edit_sharpen(img: np.ndarray, rng) -> np.ndarray:
    from .synth.augment import unsharp

    return unsharp(img, 1.0, 1.0)


def _edit_noise(img: np.ndarray, rng) -> np.ndarray:
    return np.clip(img + rng.normal(0.0, 8.0, img.shape), 0, 255).astype(np.uint8)


def _edit_jpeg(img: np.ndarray, rng) -> np.ndarray:
    from .synth.augment import jpeg

    return jpeg(img, 30)


def _edit_contrast(img: np.ndarray, rng) -> np.ndarray:
    return np.clip((img.astype(np.float32) - 128.0) * 1.4 + 128.0, 0, 255).astype(np.uint8)


# photo edits of the whole query image (uint8 RGB, rng seeded per query)
PHOTO_EDITS = {"none": lambda img, rng: img, "blur 1 px": _edit_blur, "sharpen": _edit_sharpen,
               "noise 8": _edit_noise, "jpeg 30": _edit_jpeg, "contrast 1.4": _edit_contrast}


def log2_depth_change(pose: np.ndarray, start: np.ndarray) -> float:
    """How far `pose` moved from `start` along the ray, log2 of the distance ratio."""
    return float(np.log2(np.linalg.norm(pose[:, 3]) / np.linalg.norm(start[:, 3])))


def _true_pose_drift(pipe: CascadePipeline, prep, image: np.ndarray, K: np.ndarray,
                     truth: np.ndarray) -> list[float]:
    """The true pose (normalised frame) chained through every stage: each stage's log2
    depth change from it; from the truth any change is the refiner's drift."""
    truth = np.asarray(truth, float)
    c = Candidate(-1, 0.0, float("nan"), truth, [truth])
    pipe.refine(prep, image, np.asarray(K, float), [c], len(pipe.runners.refiner_sizes))
    return [log2_depth_change(p, truth) for p in c.stage_poses[1:]]


# visible-fraction bands (BOP visib_fract) of the drift table, [lo, hi)
VISIBILITY_BANDS = ((0.0, 0.5), (0.5, 0.8), (0.8, 1.01))


def _rank_correlation(a: np.ndarray, b: np.ndarray) -> float | None:
    """Spearman's rank correlation (ranks by order; LM-O's visible fractions rarely tie)."""
    if len(a) < 3:
        return None
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def drift_by_visibility(model, root: str, objects, shots: int, limit: int, skip: int = 0,
                        bands=VISIBILITY_BANDS) -> list[dict]:
    """The depth drift from the true LM-O pose split by how much of the object is visible
    (`visib_fract`): a refiner that reads a partly hidden object as a smaller one pushes
    it further the more is hidden.  Per object and band (and over all queries), the median
    log2 drift after stage 1 and after the last stage; over all, also the rank correlation
    of the visible fraction with the stage-1 drift."""
    rows = []
    for obj, task, prep, pipe in _lmo_objects(model, root, objects, shots, limit, skip):
        frame = task.support.frame
        vis = np.array([q.visib_fract for q in task.queries])
        drift = np.array([_true_pose_drift(pipe, prep, q.read_image(), q.K,
                                           frame.normalise_pose(q.pose))
                          for q in task.queries])
        for band, sel in [(f"{lo:.1f}-{min(hi, 1.0):.1f}", (vis >= lo) & (vis < hi))
                          for lo, hi in bands] + [("all", np.ones(len(vis), bool))]:
            d = drift[sel]
            rows.append({"object": obj, "visible": band, "n": int(sel.sum()),
                         "median_visible": float(np.median(vis[sel])) if len(d) else None,
                         "median_depth_change_log2_stage1":
                             float(np.median(d[:, 0])) if len(d) else None,
                         "median_depth_change_log2_last":
                             float(np.median(d[:, -1])) if len(d) else None,
                         "rank_corr_stage1":
                             _rank_correlation(vis, drift[:, 0]) if band == "all" else None})
    return rows


def photo_edit_response(model, root: str, objects, shots: int, limit: int,
                        skip: int = 0) -> list[dict]:
    """How far the refiner moves the true LM-O pose in depth when the query photo is edited
    (`PHOTO_EDITS`: blur, unsharp mask, noise, JPEG, contrast) and nothing else changes:
    a depth output that follows image quality reads it as a depth cue.  Per object and
    edit, the median log2 depth change from the true pose after stage 1 and after the last
    stage.  `model` is a `Cas6D` or a set of runners."""
    rows = []
    for obj, task, prep, pipe in _lmo_objects(model, root, objects, shots, limit, skip):
        frame = task.support.frame
        change: dict[str, list] = {name: [] for name in PHOTO_EDITS}
        for q in task.queries:
            truth = frame.normalise_pose(q.pose)
            image = q.read_image()
            for name, edit in PHOTO_EDITS.items():
                change[name].append(_true_pose_drift(
                    pipe, prep, edit(image, np.random.default_rng(q.image_id)), q.K, truth))
        for name, m in change.items():
            m = np.asarray(m)
            rows.append({"object": obj, "edit": name, "n": len(m),
                         "median_depth_change_log2_stage1": float(np.median(m[:, 0])),
                         "median_depth_change_log2_last": float(np.median(m[:, -1]))})
    return rows


def _fmt(x, percent: bool) -> str:
    """A table cell: a fraction as a whole percent, or an angle to 0.1; '-' when absent."""
    if x is None:
        return "-"
    return f"{100 * x:.0f}" if percent else f"{x:.1f}"


def _print_table(head: list[str], rows: list[list], first: bool = False) -> None:
    """A markdown table on stdout, after a blank line unless it is the first."""
    print(("" if first else "\n") + "| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(str(c) for c in r) + " |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--val-batches", type=int, default=8)
    ap.add_argument("--lmo", default="../shared/data/lmo")
    ap.add_argument("--objects", default="1,5,12")
    ap.add_argument("--shots", type=int, default=32)
    ap.add_argument("--limit", type=int, default=20, help="LM-O queries per object (0: all)")
    ap.add_argument("--skip", type=int, default=0,
                    help="leave out the first N LM-O queries per object (50: the report's "
                         "held-out queries)")
    ap.add_argument("--sides", default="320")
    ap.add_argument("--synth", default="",
                    help="SynthConfig overrides of the refiner's validation objects, e.g. "
                         "'mesh_prob=1,recolor_prob=0' (textured asset meshes only)")
    ap.add_argument("--skip-refiner", action="store_true")
    ap.add_argument("--skip-detector", action="store_true")
    ap.add_argument("--skip-selector", action="store_true")
    ap.add_argument("--skip-framing", action="store_true")
    ap.add_argument("--skip-translation", action="store_true",
                    help="skip the refiner's translation response on LM-O")
    ap.add_argument("--synthetic-framing", type=int, default=0, metavar="GROUPS",
                    help="also the framing table on this many held-out synthetic objects "
                         "(8 queries each)")
    ap.add_argument("--synth-framing", default="",
                    help="SynthConfig overrides of those objects' scenes, e.g. "
                         "'detector_session_bg=1' (queries against the support capture's "
                         "own background photos)")
    ap.add_argument("--photo-edits", action="store_true",
                    help="also the depth change from the true LM-O pose with the query photo "
                         "blurred, sharpened, noised, JPEG-compressed or contrast-stretched")
    ap.add_argument("--rendered-object", action="store_true",
                    help="also the translation table with the object in the support and/or "
                         "query photos replaced by a render of its LM-O mesh at its pose")
    ap.add_argument("--rendered-sides", default=",".join(RENDERED_SIDES),
                    help=f"comma-separated sides of the rendered-object table, of: "
                         f"{', '.join(RENDERED_SIDES)}")
    ap.add_argument("--drift-by-visibility", action="store_true",
                    help="also the depth drift from the true LM-O pose per visible-fraction "
                         "band (visib_fract), and its rank correlation with the visible share")
    ap.add_argument("--synthetic-translation", type=int, default=0, metavar="GROUPS",
                    help="also the translation table on this many held-out synthetic objects "
                         "(--per-group queries each), once per --synth-translation setting")
    ap.add_argument("--synth-translation", action="append", default=None, metavar="SPEC",
                    help="SynthConfig overrides of those scenes, repeatable (one table each; "
                         "'' = the validation defaults), e.g. 'support.resolution=0.4:0.6'")
    ap.add_argument("--synth-targets", default="", metavar="IDS",
                    help="comma-separated mesh ids the synthetic translation scenes show, one "
                         "per group in turn (e.g. 'ply:../shared/data/lmo/models/obj_000005.ply': "
                         "renders of an evaluation object, measured, never trained on)")
    ap.add_argument("--per-group", type=int, default=6,
                    help="queries per synthetic object in the translation table")
    ap.add_argument("--fuse-weight", type=float, default=CascadeConfig().trunk_weight,
                    help="weight of the trunk's stride-16 cosine in the selector table's "
                         "fused view scores (`fused_view_scores`; default: the pipeline's "
                         "`trunk_weight`)")
    ap.add_argument("--onnx", default=None, metavar="MODEL_DIR",
                    help="run the framing and translation tables on the onnxruntime sessions "
                         "of an export (e.g. service/models) instead of the checkpoint in "
                         "PyTorch eager: the same weights, faster")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    model, _ = Cas6D.load(args.checkpoint)
    model.eval()
    synth = parse_synth(args.synth)
    ref, chained, resp = [], {}, []
    if not args.skip_refiner:
        ref, chained = refiner_report(model, args.val_batches, synth=synth)
        resp = [rotation_response(model, s, synth=synth)
                for s in range(model.cfg.refiner.stages)]
    _print_table(["stage", "component", "mean abs predicted", "mean abs true", "correlation"],
                 [[r["stage"], r["component"], f"{r['mean_abs_pred']:.3f}",
                   f"{r['mean_abs_true']:.3f}", f"{r['corr']:.2f}"] for r in ref], first=True)
    if chained:
        print("\nchained median point error (object radii, mean over batches): start "
              f"{chained['s1_before']:.3f} -> " + " / ".join(
                  f"{chained[f's{i + 1}_after']:.3f}" for i in range(model.cfg.refiner.stages)))
    _print_table(["stage", "turn (rad)", "samples", "right sign %", "mean correction / turn"],
                 [[r["stage"], r["turn"], r["n"], f"{100 * r['sign_agreement']:.0f}",
                   f"{r['gain']:.2f}"] for r in resp])
    objects = [int(o) for o in args.objects.split(",")]
    det = [] if args.skip_detector else detector_report(
        model, args.lmo, objects, args.shots, args.limit,
        tuple(int(s) for s in args.sides.split(",")), args.skip)
    _print_table(["object", "detection side", "n", "peak within 1 cell %",
                  "size ratio at true cell"],
                 [[r["object"], r["side"], r["n"], f"{100 * r['peak_within_1_cell']:.0f}",
                   f"{r['median_size_ratio_at_true_cell']:.2f}"] for r in det])
    sel = [] if args.skip_selector else selector_report(
        model, args.lmo, objects, args.shots, args.limit, args.skip, args.fuse_weight)
    _print_table(["object", "n", "selector top-1 %", "top-3 %", "median view error (deg)",
                  "feature cosine top-1 %", "its median view error (deg)",
                  "trunk-16 cosine top-1 %", "its median view error (deg)",
                  "fused top-1 %", "fused top-3 %", "fused median view error (deg)"],
                 [[r["object"], r["n"], f"{100 * r['top1']:.0f}", f"{100 * r['top3']:.0f}",
                   f"{r['median_view_err_deg']:.1f}", f"{100 * r['cosine_top1']:.0f}",
                   f"{r['cosine_median_view_err_deg']:.1f}",
                   *(_fmt(r.get(k), p) for k, p in (
                       ("trunk16_cosine_top1", True), ("trunk16_cosine_median_view_err_deg", False),
                       ("fused_top1", True), ("fused_top3", True),
                       ("fused_median_view_err_deg", False)))] for r in sel])
    lmo_model = model
    if args.onnx:
        from service.cascade.manifest import load_manifest
        from service.cascade.onnx_runners import OnnxRunners

        lmo_model = OnnxRunners(load_manifest(args.onnx), threads=args.threads)
    frame = [] if args.skip_framing else framing_report(
        lmo_model, args.lmo, objects, args.shots, args.limit, args.skip)
    if args.synthetic_framing:
        frame += synthetic_framing_report(model, args.synthetic_framing, 8,
                                          synth=parse_synth(args.synth_framing))
    _print_table(["object", "box", "n", "centre within 0.1 diameter %",
                  "median centre error (diameters)", "median abs log2 size error"],
                 [[r["object"], r["box"], r["n"], f"{100 * r['centre_within_0.1d']:.0f}",
                   f"{r['median_centre_err_d']:.3f}", f"{r['median_abs_log2_size_err']:.3f}"]
                  for r in frame])
    trans = [] if args.skip_translation else translation_response(
        lmo_model, args.lmo, objects, args.shots, args.limit, args.skip)
    if args.synthetic_translation:
        for spec in args.synth_translation or [""]:
            synth = parse_synth(spec)
            if args.synth_targets:
                synth["targets"] = tuple(args.synth_targets.split(","))
            trans += synthetic_translation_response(
                lmo_model, args.synthetic_translation, args.per_group, synth=synth,
                label=f"synthetic {spec or 'defaults'}")
    if args.rendered_object:
        sides = tuple(args.rendered_sides.split(","))
        unknown = [x for x in sides if x not in RENDERED_SIDES]
        if unknown:
            ap.error(f"--rendered-sides: unknown {unknown}; choose from {list(RENDERED_SIDES)}")
        trans += rendered_object_translation(lmo_model, args.lmo, objects, args.shots,
                                             args.limit, args.skip, sides)
    _print_table(["object", "start", "stage", "n", "median depth change (log2)",
                  "median x change (radii)", "right sign %", "median correction / move"],
                 [[r["object"], r["start"], r["stage"], r["n"],
                   f"{r['median_depth_change_log2']:+.3f}", f"{r['median_x_change_radii']:+.3f}",
                   _fmt(r["right_sign"], True),
                   "-" if r["gain"] is None else f"{r['gain']:.2f}"] for r in trans])
    edits = photo_edit_response(lmo_model, args.lmo, objects, args.shots, args.limit,
                                args.skip) if args.photo_edits else []
    _print_table(["object", "photo edit", "n", "median depth change (log2), stage 1",
                  "after the last stage"],
                 [[r["object"], r["edit"], r["n"], f"{r['median_depth_change_log2_stage1']:+.3f}",
                   f"{r['median_depth_change_log2_last']:+.3f}"] for r in edits])
    vis = drift_by_visibility(lmo_model, args.lmo, objects, args.shots, args.limit,
                              args.skip) if args.drift_by_visibility else []

    def _signed(x):
        return "-" if x is None else f"{x:+.3f}"

    _print_table(["object", "visible", "n", "median visible", "median depth change (log2), "
                  "stage 1", "after the last stage", "rank corr. visible / stage 1"],
                 [[r["object"], r["visible"], r["n"],
                   "-" if r["median_visible"] is None else f"{r['median_visible']:.2f}",
                   _signed(r["median_depth_change_log2_stage1"]),
                   _signed(r["median_depth_change_log2_last"]),
                   "-" if r["rank_corr_stage1"] is None else f"{r['rank_corr_stage1']:+.2f}"]
                  for r in vis])
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"checkpoint": args.checkpoint, "refiner": ref, "chained": chained,
                       "rotation_response": resp,
                       "detector": det, "selector": sel, "framing": frame,
                       "translation": trans, "photo_edits": edits,
                       "drift_by_visibility": vis}, f, indent=1)


if __name__ == "__main__":
    main()
