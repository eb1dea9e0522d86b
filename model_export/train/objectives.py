"""Per-module losses on collated batches (NumPy in, scalar torch loss + metrics out).

Detector: CenterNet focal loss on a Gaussian heat map at stride 8, L1 on
log2 scale and sub-cell offset at the true cell.  Selector: cross-entropy
over all (view, rotation) pairs, L1 on the residual angle of the true pair.
Refiner: per stage, the point distance of design §5 between the cube moved by
the predicted and by the true pose (plus a small cross-entropy on the true
bin) and a confidence target; stages run in sequence with the pose detached.
The point distance is taken per pose component (rotation, offset, scale), each
applied with the true values of the others, so that depth errors do not drown
the rotation and offset gradients.
A later stage only sees the previous stage's output part of the time: the
other samples start from the true pose moved by a random residual inside that
stage's own range, so stages 2 and 3 learn the fine corrections their halved
ranges are for even while stage 1 still leaves larger errors.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import asdict

import numpy as np
import torch
import torch.nn.functional as F

from service.cascade.config import refiner_matching
from service.cascade.pipeline import stack_grids, stage_inputs
from service.cascade.runners import named_maps, selector_map
from service.geometry import CROP_SIZE
from service.geometry.cascade import cube_points, pose_update, stage_camera

from ..nets import Cas6D
from ..nets.losses import apply_residual, bin_targets, point_loss

STRIDE = 8
CONF_THRESHOLD = 0.1  # point distance (object radii) under which a candidate counts as right
FRESH_FRACTION = 0.5  # share of stage-2/3 samples started from a fresh in-range perturbation
FRESH_EXTENT = 0.9  # fresh residual components are uniform in ±FRESH_EXTENT · stage range


def _chw(images: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))).float()


def _group_features(model: Cas6D, b: dict, crops_per_sample: tuple[int, ...],
                    selector: bool = False) -> torch.Tensor:
    """f8 (or with `selector`, the selector's map) of each sample's support crops, computed
    once per object group in the batch.  What the frozen parts of the feature network give
    for a group's crops cannot change, so it is also kept for the next batches of the same
    group (a selector group is 80 crops): the f8 itself when the FPN is frozen, the trunk
    taps under a trainable retrieval path."""
    groups, first, inverse = np.unique(b["group"], return_index=True, return_inverse=True)
    per_group = [_support_f8(model, b["supports"][i], selector) for i in first]
    f8 = torch.stack(per_group).reshape(len(groups), *crops_per_sample, *per_group[0].shape[-3:])
    return f8[torch.from_numpy(inverse.reshape(-1))]


_CACHED_GROUPS = 4


def _cached(model: Cas6D, kind: str, flat: np.ndarray, compute):
    """compute(images) under no_grad, kept for the last few groups of crops seen."""
    cache = model.__dict__.setdefault("_frozen_support_f8", OrderedDict())
    key = (kind, flat.shape,
           hashlib.blake2b(np.ascontiguousarray(flat).data, digest_size=16).digest(),
           torch.is_autocast_enabled("cpu"))
    if key not in cache:
        with torch.no_grad():
            cache[key] = compute(_chw(flat))
        while len(cache) > _CACHED_GROUPS:
            cache.popitem(last=False)
    return cache[key]


def _support_f8(model: Cas6D, sup: np.ndarray, selector: bool = False) -> torch.Tensor:
    """f8 (or the selector's map) of one group's support crops (any leading shape) as
    (n, C, h, w)."""
    flat = sup.reshape(-1, *sup.shape[-3:])
    feats = model.features
    if selector and feats.ret is not None:
        if not any(p.requires_grad for p in feats.ret.parameters()):
            return _cached(model, "s8", flat, lambda x: feats.retrieval_map(feats.trunk_taps(x)))
        return feats.retrieval_map(_cached(model, "taps", flat, feats.trunk_taps))
    if any(p.requires_grad for p in feats.fpn_parameters()):
        return feats(_chw(flat))[0]
    return _cached(model, "f8", flat, lambda x: feats(x)[0])


def detector_loss(model: Cas6D, b: dict):
    img = _chw(b["image"])
    q8 = model.features(img)[0]
    s8 = _group_features(model, b, (b["supports"].shape[1],))
    colour = torch.from_numpy(b["colour"]).float()
    losses, hits = [], []
    for i in range(len(img)):
        heat, log2s, off = model.detector(q8[i : i + 1], s8[i], colour[i : i + 1])
        h, w = heat.shape[-2:]
        c = torch.from_numpy(b["center"][i])
        cell = torch.clamp(((c + 0.5) / STRIDE).floor().long(), min=0)
        j, k = int(min(cell[0], w - 1)), int(min(cell[1], h - 1))
        ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        gx, gy = (c[0] + 0.5) / STRIDE - 0.5, (c[1] + 0.5) / STRIDE - 0.5
        sigma = max(1.0, float(2 ** b["log2_scale"][i]) * 0.95 * CROP_SIZE / STRIDE / 6)
        target = torch.exp(-((xs - gx) ** 2 + (ys - gy) ** 2) / (2 * sigma**2))
        target[k, j] = 1.0
        p = torch.sigmoid(heat[0]).clamp(1e-4, 1 - 1e-4)
        pos = target == 1.0
        focal = -(((1 - p) ** 2) * torch.log(p))[pos].sum() - (
            ((1 - target) ** 4) * (p**2) * torch.log(1 - p))[~pos].sum()
        off_t = torch.stack([(c[0] + 0.5) / STRIDE - (j + 0.5), (c[1] + 0.5) / STRIDE - (k + 0.5)])
        l_off = (off[0, :, k, j] - off_t).abs().sum()
        l_scale = (log2s[0, k, j] - float(b["log2_scale"][i])).abs()
        losses.append(focal + l_off + 2.0 * l_scale)
        hits.append(float(int(heat[0].argmax()) == k * w + j or _near(heat[0], k, j)))
    loss = torch.stack(losses).mean()
    return loss, {"loss": loss.item(), "peak_hit": float(np.mean(hits))}


def _near(heat: torch.Tensor, k: int, j: int) -> bool:
    idx = int(heat.argmax())
    return abs(idx // heat.shape[1] - k) <= 1 and abs(idx % heat.shape[1] - j) <= 1


def selector_loss(model: Cas6D, b: dict, soft_deg: float | None = None):
    q = _chw(b["query"])
    n, r = b["supports"].shape[1:3]
    q8 = selector_map(named_maps(model.features.output_names, model.features(q)))
    s8 = _group_features(model, b, (n, r), selector=True)
    logits, residual = model.selector(q8, s8, torch.from_numpy(b["view_dirs"]).float())
    return selector_objective(logits, residual, b, soft_deg)


def view_angles_deg(view_cos: torch.Tensor) -> torch.Tensor:
    """Angles in degrees between each support view's direction and the query's, from their
    cosines."""
    return torch.rad2deg(torch.arccos(view_cos.clamp(-1.0, 1.0)))


def soft_view_targets(view_cos: torch.Tensor, soft_deg: float) -> torch.Tensor:
    """(B,N) target distribution over the support views: exp(-(angle / soft_deg)^2) of each
    view's angle to the query viewpoint, normalised.  Views a few degrees apart are almost
    equally good starts; a one-hot target on the nearest asks the selector to tell them
    apart and treats the runner-up like a view from the far side."""
    w = torch.exp(-(view_angles_deg(view_cos) / float(soft_deg)) ** 2)
    return w / w.sum(1, keepdim=True)


def selector_objective(logits: torch.Tensor, residual: torch.Tensor, b: dict,
                       soft_deg: float | None = None):
    """Loss and statistics of selector outputs (B,N,R).  Default: cross-entropy over every
    (view, rotation) pair against the nearest view at its nearest rotation.  With `soft_deg`:
    cross-entropy of the views (log-sum-exp over rotations) against `soft_view_targets`,
    plus cross-entropy over the nearest view's rotations.  Both add the residual angle's L1."""
    bsz, _, r = logits.shape
    tv = torch.from_numpy(np.asarray(b["target_view"]))
    tr = torch.from_numpy(np.asarray(b["target_rot"]))
    view_cos = torch.from_numpy(np.asarray(b["view_cos"], np.float32))
    flat_t = tv * r + tr
    logits = logits.float()
    if soft_deg:
        views = torch.logsumexp(logits, 2)
        target = soft_view_targets(view_cos, soft_deg)
        ce = -(target * F.log_softmax(views, 1)).sum(1).mean() + F.cross_entropy(
            logits[torch.arange(bsz), tv], tr)
    else:
        ce = F.cross_entropy(logits.reshape(bsz, -1), flat_t)
    res = residual.float().reshape(bsz, -1)[torch.arange(bsz), flat_t]
    l_res = (res - torch.from_numpy(np.asarray(b["target_residual"], np.float32))).abs().mean()
    loss = ce + 2.0 * l_res
    view_rank = logits.amax(2).argsort(1, descending=True)
    top1 = (view_rank[:, 0] == tv).float().mean()
    top3 = (view_rank[:, :3] == tv[:, None]).any(1).float().mean()
    # how far the chosen view is from the query viewpoint, against the nearest view's distance
    angles = view_angles_deg(view_cos)
    view_err = angles[torch.arange(bsz), view_rank[:, 0]].mean()
    best_err = angles.amin(1).mean()
    return loss, {"loss": loss.item(), "top1": float(top1), "top3": float(top3),
                  "res_err_deg": float(np.degrees(l_res.item())),
                  "view_err_deg": float(view_err), "view_err_best_deg": float(best_err)}


def moved_pose(pose: np.ndarray, K_crop: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """A pose (query crop camera) moved by a residual in its own stage camera, exactly as the
    refiner applies its output."""
    cam = stage_camera(K_crop, pose, CROP_SIZE)
    return cam.pose_from_crop(pose_update(cam.pose_to_crop(pose), residual, cam.K))


def perturb_in_range(pose_gt: np.ndarray, K_crop: np.ndarray, ranges: np.ndarray,
                     rng: np.random.Generator, extent: float = FRESH_EXTENT) -> np.ndarray:
    """The true pose moved by a residual drawn uniformly inside a stage's ranges."""
    residual = rng.uniform(-1.0, 1.0, 6) * extent * np.asarray(ranges, float)
    return moved_pose(pose_gt, K_crop, residual)


COMPONENTS = ((0, 3), (3, 5), (5, 6))  # rotation, image-plane offset, log2 scale


def disentangled_point_loss(pose_stage, residual, target, K_stage, true_stage, pts,
                            weights=(1.0, 1.0, 1.0)):
    """Point distance per pose component: each group of predicted components is applied with
    the true values of the others.  A depth error of a few tenths of a radius otherwise
    dominates every point's distance, and the norm then hands the rotation and offset
    outputs almost no gradient (seen: after 1,800 joint steps the refiner turned poses by
    ~1° on synthetic data while correcting scale)."""
    losses = []
    for (lo, hi), w in zip(COMPONENTS, weights, strict=True):
        mixed = torch.cat([target[:, :lo], residual[:, lo:hi], target[:, hi:]], 1)
        losses.append(w * point_loss(apply_residual(pose_stage, mixed, K_stage), true_stage, pts))
    return torch.stack(losses).sum()


def refiner_loss(model: Cas6D, b: dict, points: torch.Tensor | None = None,
                 fresh: float = FRESH_FRACTION, rng: np.random.Generator | None = None,
                 disentangle: bool = True, record: list | None = None,
                 rot_weight: float = 1.0, ce_weight: float | None = None):
    """`record`, when given, receives (stage, predicted residual, true residual) per stage.
    `rot_weight` scales the rotation term of the per-component loss; `ce_weight` replaces the
    config's weight of the bin cross-entropy (which, unlike the point distance, does not
    shrink with the object's lever arm, so it pushes the rotation bins as hard as the scale)."""
    cfg = model.cfg.refiner
    ce_weight = cfg.ce_weight if ce_weight is None else ce_weight
    rng = rng if rng is not None else np.random.default_rng(int(torch.randint(2**31, ())))
    bsz, v = b["supports"].shape[:2]
    q = _chw(b["query"])
    sup = _chw(b["supports"].reshape(-1, *b["supports"].shape[2:]))
    maps = model.features(torch.cat([q, sup]))
    q_maps = [m[:bsz] for m in maps]
    s_maps = [m[bsz:].reshape(bsz, v, *m.shape[1:]) for m in maps]
    pts = points if points is not None else torch.from_numpy(cube_points(4)).float()
    poses = [p for p in b["pose_init"]]
    match = refiner_matching(asdict(cfg))
    total, stats = 0.0, {}
    for s, stage in enumerate(model.refiner.stages):
        if s > 0 and fresh > 0:
            ranges = stage.ranges.numpy()
            poses = [perturb_in_range(b["pose_gt"][i], b["query_K"][i], ranges, rng)
                     if rng.random() < fresh else poses[i] for i in range(bsz)]
        inputs = [stage_inputs(poses[i], b["query_K"][i], b["support_K"][i],
                               b["support_poses"][i], stage.n, CROP_SIZE, match[s])
                  for i in range(bsz)]
        grids = [torch.from_numpy(g) for g in stack_grids(inputs)]
        residual, logits, conf = stage(q_maps[s], s_maps[s], *grids)
        pose_stage = torch.from_numpy(np.stack([x.pose_stage for x in inputs])).float()
        K_stage = torch.from_numpy(np.stack([x.camera.K for x in inputs])).float()
        target = torch.from_numpy(np.stack([x.target(b["pose_gt"][i])
                                            for i, x in enumerate(inputs)])).float()
        true_stage = apply_residual(pose_stage.double(), target.double(), K_stage.double()).float()
        pred = apply_residual(pose_stage, residual, K_stage)
        l_pts = (disentangled_point_loss(pose_stage, residual, target, K_stage, true_stage, pts,
                                         (rot_weight, 1.0, 1.0))
                 if disentangle else point_loss(pred, true_stage, pts))
        loss = cfg.stage_weights[s] * l_pts
        if cfg.head == "bins":
            clipped = torch.maximum(torch.minimum(target, stage.ranges), -stage.ranges)
            ce = F.cross_entropy(logits.reshape(-1, stage.bins),
                                 bin_targets(clipped, stage.centres).reshape(-1))
            loss = loss + ce_weight * ce
        with torch.no_grad():
            dist = _point_dist(pred, true_stage, pts)
            before = _point_dist(pose_stage, true_stage, pts)
        conf_t = (dist < CONF_THRESHOLD).float()
        loss = loss + 0.1 * F.binary_cross_entropy_with_logits(conf, conf_t)
        total = total + loss
        stats[f"s{s + 1}_before"] = float(before.median())
        stats[f"s{s + 1}_after"] = float(dist.median())
        res_np = residual.detach().double().numpy()
        if record is not None:
            record.append((s, res_np, target.double().numpy()))
        poses = [x.apply(res_np[i]) for i, x in enumerate(inputs)]
    stats["loss"] = total.item()
    return total, stats


def _point_dist(a: torch.Tensor, b: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    pa = pts @ a[:, :, :3].transpose(1, 2) + a[:, None, :, 3]
    pb = pts @ b[:, :, :3].transpose(1, 2) + b[:, None, :, 3]
    return (pa - pb).norm(dim=-1).mean(1)


OBJECTIVES = {"detector": detector_loss, "selector": selector_loss, "refiner": refiner_loss}
