"""Query path: detector peaks -> checked and framed by the selector -> selector top-K ->
K candidates through the refiner stages -> best.  K external poses (an initialiser's, a
tracker's) can stand in for the front end.

All geometry comes from `service.geometry`; the networks are reached only
through `StageRunners`, so this file is the single orchestration for the
onnxruntime service and the PyTorch evaluation alike.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from ..colour import colour_map
from ..geometry import (
    CROP_FILL,
    CropWarp,
    camera_center,
    initial_pose,
    inplane_angle,
    object_crop,
    ray_crop,
)
from ..geometry.cascade import (
    hypothesis_points,
    pose_residual,
    pose_update,
    sampling_grid,
    stage_camera,
    volume_points,
)
from .config import CascadeConfig
from .prepare import PreparedSupport, to_chw
from .ranking import consensus_order
from .retrieval import fused_view_scores, unit_channels, unit_cosine
from .runners import StageRunners, named_maps, selector_map


@dataclass
class StageInputs:
    """One candidate's refiner-stage input grids and the stage camera they live in."""

    camera: CropWarp  # query crop camera -> stage camera
    pose_stage: np.ndarray  # current pose in the stage camera
    query_grid: np.ndarray  # (n³, 2)
    support_grid: np.ndarray  # (V, n³, 2)
    match_query_grid: np.ndarray | None = None  # (m³, 2): the match cube in the query crop
    match_support_grid: np.ndarray | None = None  # (V, H, m³, 2): under each rotation hypothesis
    shift_query_grid: np.ndarray | None = None  # (Ht, m³, 2): the match cube's object points
    # seen in the query from the pose moved by each translation hypothesis
    shift_support_grid: np.ndarray | None = None  # (V, m³, 2): the same points in the supports

    def apply(self, residual: np.ndarray) -> np.ndarray:
        """The pose (query crop camera) after this stage's predicted residual."""
        return self.camera.pose_from_crop(pose_update(self.pose_stage, residual, self.camera.K))

    def target(self, pose_true_crop: np.ndarray) -> np.ndarray:
        """The residual that moves the current pose onto the true one (training target)."""
        return pose_residual(self.pose_stage, self.camera.pose_to_crop(pose_true_crop),
                             self.camera.K)


def stage_inputs(pose_crop: np.ndarray, K_crop: np.ndarray, support_K, support_poses, n: int,
                 size: int, match: tuple[int, np.ndarray] | None = None) -> StageInputs:
    """Grids of the stage cube (n³ cells about the current pose) in the query crop and supports.

    `pose_crop` is the current normalised pose in the query crop camera;
    `support_poses` are normalised poses in each support crop camera.  `match`
    (`config.Matching`) adds the grids of an m³ cube under each rotation hypothesis, which
    the stage compares with the query to score its rotation bins; with translation
    hypotheses, also where the query shows the cube's object points when the pose is moved
    by each one (the supports see them where they are), to score the offset and scale bins.
    """
    cam = stage_camera(K_crop, pose_crop, size)
    pose_stage = cam.pose_to_crop(pose_crop)
    pts = volume_points(pose_stage, n)
    pairs = list(zip(support_K, support_poses, strict=True))
    x = StageInputs(cam, pose_stage, sampling_grid(pts, K_crop, pose_crop, size),
                    np.stack([sampling_grid(pts, k, p, size) for k, p in pairs]))
    if match is not None:
        m, omegas, shifts = match
        hyp = hypothesis_points(pose_stage, m, omegas).reshape(-1, 3)
        cube = volume_points(pose_stage, m)
        x.match_query_grid = sampling_grid(cube, K_crop, pose_crop, size)
        x.match_support_grid = np.stack([sampling_grid(hyp, k, p, size).reshape(
            len(omegas), m**3, 2) for k, p in pairs])
        if shifts is not None:  # the pose each residual would give, as the stage applies it
            x.shift_query_grid = np.stack([sampling_grid(cube, K_crop, x.apply(r), size)
                                           for r in shifts])
            x.shift_support_grid = np.stack([sampling_grid(cube, k, p, size) for k, p in pairs])
    return x


def stack_grids(inputs: list[StageInputs]) -> tuple[np.ndarray, ...]:
    """The refiner stage's grid inputs for a batch of candidates (matching grids if built)."""
    grids = [np.stack([x.query_grid for x in inputs]), np.stack([x.support_grid for x in inputs])]
    if inputs[0].match_query_grid is not None:
        grids += [np.stack([x.match_query_grid for x in inputs]),
                  np.stack([x.match_support_grid for x in inputs])]
    if inputs[0].shift_query_grid is not None:
        grids += [np.stack([x.shift_query_grid for x in inputs]),
                  np.stack([x.shift_support_grid for x in inputs])]
    return tuple(grids)


@dataclass
class Detection:
    center: np.ndarray  # (2,) pixels in the query
    scale: float  # object diameter in px / (fill * crop size)
    score: float  # sigmoid of the heat-map peak
    logit: float = float("nan")  # the heat-map peak's logit

    def box(self, crop_size: int) -> np.ndarray:
        half = 0.5 * self.scale * CROP_FILL * crop_size
        return np.concatenate([self.center - half, self.center + half])


class Selection(NamedTuple):
    """The selector's answer for one query crop against the support views."""

    logits: np.ndarray  # (N,R) per view and prepared rotation
    residual: np.ndarray  # (N,R) in-plane residual angles, radians
    view_score: np.ndarray  # (N,) ranks the views: the best logit, or fused with the trunk


@dataclass
class Candidate:
    view: int
    angle: float
    select_logit: float
    pose: np.ndarray  # normalised object -> query camera
    stage_poses: list
    confidence: float = float("nan")
    view_score: float = float("nan")  # the view's `Selection.view_score`


DEFAULT_TOP_K = 3
_SELECTOR_READS = ("f8", "s8", "t16")  # the feature maps `selector_logits` may read


def _logsumexp(x: np.ndarray) -> float:
    m = float(np.max(x))
    return m + float(np.log(np.exp(np.asarray(x, float) - m).sum()))


def _sigmoid(x: float) -> float:
    return float(1.0 / (1.0 + np.exp(-x)))


def resize_for_detection(image: np.ndarray, max_side: int) -> tuple[np.ndarray, float]:
    """Resize so the long side is `max_side`, then pad to multiples of 32; returns the factor."""
    h, w = image.shape[:2]
    a = max_side / max(h, w)
    nh, nw = max(1, round(h * a)), max(1, round(w * a))
    small = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA if a < 1 else cv2.INTER_LINEAR)
    ph, pw = -nh % 32, -nw % 32
    return np.pad(small, ((0, ph), (0, pw), (0, 0))), a


def decode_detection(heat: np.ndarray, log2_scale: np.ndarray, offset: np.ndarray,
                     factor: float, stride: int = 8) -> Detection:
    """Argmax cell -> centre (sub-cell offset in cells), scale and score in the original image."""
    return decode_peaks(heat, log2_scale, offset, factor, 1, stride)[0]


def decode_peaks(heat: np.ndarray, log2_scale: np.ndarray, offset: np.ndarray, factor: float,
                 n: int, stride: int = 8) -> list[Detection]:
    """The `n` highest local maxima (3 x 3) of the heat map as detections, highest first."""
    h = heat[0]
    ys, xs = np.nonzero(h >= cv2.dilate(h, np.ones((3, 3), np.uint8)))
    out = []
    for k in np.argsort(-h[ys, xs], kind="stable")[:n]:
        i, j = ys[k], xs[k]
        u = stride * (j + 0.5 + offset[0, 0, i, j]) - 0.5
        v = stride * (i + 0.5 + offset[0, 1, i, j]) - 0.5
        center = (np.array([u, v]) + 0.5) / factor - 0.5
        out.append(Detection(center, float(2.0 ** log2_scale[0, i, j]) / factor,
                             _sigmoid(h[i, j]), float(h[i, j])))
    return out


class CascadePipeline:
    def __init__(self, runners: StageRunners, cfg: CascadeConfig | None = None):
        self.runners = runners
        self.cfg = cfg or CascadeConfig()

    # ---- stages ----
    def detector_kernels(self, prep: PreparedSupport) -> np.ndarray:
        """Stride-8 features of the upright crops of the first supports (FPS order)."""
        return prep.rot_f8[prep.order[: self.cfg.detector_supports], self._upright(prep)]

    def detector_maps(self, prep: PreparedSupport, small: np.ndarray):
        """Heat logits, log2 scale and offset maps of one resized, padded query image (with
        its colour map when the detector takes one)."""
        f8 = self.runners.features(to_chw(small[None]))[0]
        colour = ((colour_map(prep.colour_lr, small)[None, None],)
                  if self.runners.detector_colour else ())
        return self.runners.detect(f8, self.detector_kernels(prep), *colour)

    def detect(self, prep: PreparedSupport, image: np.ndarray, peaks: int = 1
               ) -> list[Detection]:
        """The `peaks` highest heat-map peaks at each detection size, highest first."""
        found = []
        for side in self.cfg.detect_max_sides:
            small, a = resize_for_detection(image, side)
            found += decode_peaks(*self.detector_maps(prep, small), a, peaks)
        return sorted(found, key=lambda d: -d.logit)

    def verify(self, prep: PreparedSupport, image: np.ndarray, K: np.ndarray,
               dets: list[Detection]) -> tuple[Detection, Selection]:
        """The detection whose crop the selector finds most like the supports (log-sum-exp of
        its logits plus the peak's logit), and the selector's answer on that crop.  The
        detector alone takes the wrong blob for 12-34 % of the LM-O queries; the selector
        compares the candidate crop with every support view."""
        outs = self._crop_logits(prep, image, K, [(d.center, d.scale) for d in dets])
        i = int(np.argmax([crop_evidence(o) + d.logit for o, d in zip(outs, dets,
                                                                        strict=True)]))
        return dets[i], outs[i]

    def _crop(self, image: np.ndarray, K: np.ndarray, centre, scale: float) -> np.ndarray:
        return ray_crop(K, centre, scale, size=self.cfg.crop_size).warp(image)

    def _crop_logits(self, prep: PreparedSupport, image: np.ndarray, K: np.ndarray, boxes,
                     views: np.ndarray | None = None) -> list[Selection]:
        """The selector's answer on the crop of each (centre, scale) box, the crops'
        features computed in one batch."""
        maps = self.crop_features(image, K, boxes)
        read = [k for k in _SELECTOR_READS if k in maps]
        return [self.selector_logits(prep, {k: maps[k][i:i + 1] for k in read}, views)
                for i in range(len(boxes))]

    def crop_features(self, image: np.ndarray, K: np.ndarray, boxes) -> dict[str, np.ndarray]:
        """The feature stage's maps, by name, of the crops of (centre, scale) boxes, one
        batch: the selector reads its stride-8 map and the trunk's t16 when exported."""
        crops = np.stack([self._crop(image, K, c, s) for c, s in boxes])
        return named_maps(self.runners.feature_outputs, self.runners.features(to_chw(crops)))

    def select(self, prep: PreparedSupport, image: np.ndarray, K: np.ndarray, det: Detection,
               top_k: int, selected: Selection | None = None) -> list[Candidate]:
        """Top-K candidates, the K best views by `Selection.view_score` on the detection's
        crop, each at its best rotation; `selected` is the selector's answer on that very
        crop when already computed."""
        size = self.cfg.crop_size
        if selected is None:
            selected = self._crop_logits(prep, image, K, [(det.center, det.scale)])[0]
        logits, residual, view_score = selected.logits, selected.residual, selected.view_score
        best_rot = logits.argmax(1)
        out = []
        for v in np.argsort(-view_score, kind="stable")[:top_k]:
            r = best_rot[v]
            angle = float(prep.rotations[r] + residual[v, r])
            pose = initial_pose(K, det.center, det.scale, prep.crop_pose[v], prep.crop_K[v], angle,
                                size=size)
            out.append(Candidate(int(v), angle, float(logits[v, r]), pose, [pose],
                                 view_score=float(view_score[v])))
        return out

    def selector_logits(self, prep: PreparedSupport, crop: dict[str, np.ndarray],
                        views: np.ndarray | None = None) -> Selection:
        """The selector's answer for one query crop (its named feature maps, batch 1)
        against every support view, or only against `views`.  The views are ranked by the
        best logit, fused with the frozen trunk's stride-16 cosine (`retrieval.py`) when
        the model exports that map and `CascadeConfig.trunk_weight` > 0.  Against a subset
        of `views` (the box search, which reads only the logits) the score is the best
        logit and the trunk's cosine is not computed."""
        f8, dirs = prep.selector_f8, prep.view_dirs
        if views is not None:
            f8, dirs = f8[views], dirs[views]
        logits, residual = self.runners.select(selector_map(crop), f8[None], dirs[None])
        logits, residual = logits[0], residual[0]
        score = logits.max(1)
        if (views is None and self.cfg.trunk_weight > 0 and len(score) > 1
                and "t16" in crop and prep.rot_t16.size):
            cosine = unit_cosine(unit_channels(crop["t16"][0], 0), prep.unit_t16)
            score = fused_view_scores(logits, cosine, self.cfg.trunk_weight)
        return Selection(logits, residual, score)

    def search_box(self, prep: PreparedSupport, image: np.ndarray, K: np.ndarray,
                   det: Detection, view_score: np.ndarray) -> Detection:
        """The detection moved to the nearby centre and scale whose crop the selector finds
        most like the support views (`CascadeConfig.box_search`), or `det` itself when the
        search is off; `view_score` (N,) is the selector's on the detection's own crop and
        picks the views scored.  The detector's
        stride-8 peak and scale head leave errors of a few pixels and 10-20 % in size,
        which the initial pose turns into image-plane and depth errors; the selector's
        evidence peaks where the query crop is framed as the support crops are.  Each
        round tries the 3 x 3 centres x 3 scales around the box so far and keeps the best
        (scale and centre moved one at a time scored worse on LM-O)."""
        rounds = self.cfg.box_search
        if not rounds:
            return det
        views = np.argsort(-np.asarray(view_score), kind="stable")[: self.cfg.box_search_views]
        centre, scale = np.asarray(det.center, float), float(det.scale)
        for frac, step in rounds:
            diam = scale * CROP_FILL * self.cfg.crop_size
            boxes = [(centre + frac * diam * np.array([dx, dy]), scale * 2.0 ** (ls * step))
                     for ls in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
            evidence = [crop_evidence(o)
                        for o in self._crop_logits(prep, image, K, boxes, views)]
            centre, scale = boxes[int(np.argmax(evidence))]
        return Detection(centre, scale, det.score, det.logit)

    def refine(self, prep: PreparedSupport, image: np.ndarray, K: np.ndarray,
               cands: list[Candidate], stages: int) -> None:
        """Move each candidate's pose through `stages` refiner stages (in place)."""
        size, n_sup = self.cfg.crop_size, self.cfg.refiner_supports
        exact = self.cfg.align == "exact"
        q_warps = [object_crop(K, c.pose, size=size) for c in cands]
        poses = [w.pose_to_crop(c.pose) for w, c in zip(q_warps, cands, strict=True)]
        q_imgs = [w.warp(image) for w in q_warps]
        q_maps = self.runners.features(to_chw(np.stack(q_imgs)))
        # support crops turned to each candidate's in-plane orientation: exactly (features of
        # freshly cut crops) or to the nearest prepared rotation (features cached per object)
        crops = prep.crops
        s_Ks, s_poses, s_imgs, s_idx = [], [], [], []
        for pose_c, c in zip(poses, cands, strict=True):
            near = nearest_views(prep, c.pose, n_sup)
            vk, pk = [], []
            for j in near:
                angle = inplane_angle(pose_c[:, :3], prep.crop_pose[j][:, :3])
                if exact:
                    img, kk, pp = crops.turned(j, angle, size)
                    s_imgs.append(img)
                else:
                    r = int(np.argmin(np.abs(np.angle(np.exp(1j * (prep.rotations - angle))))))
                    kk, pp = crops.turned_camera(j, float(prep.rotations[r]), size)
                    s_idx.append((j, r))
                vk.append(kk)
                pk.append(pp)
            s_Ks.append(vk)
            s_poses.append(pk)
        if exact:
            s_maps = self.runners.features(to_chw(np.stack(s_imgs)))
        else:
            jj, rr = np.array(s_idx).T
            s_maps = [prep.rot_maps(level)[jj, rr].astype(np.float32) for level in range(3)]
        k = len(cands)
        for s in range(stages):
            n = self.runners.refiner_sizes[s]
            match = self.runners.refiner_match[s]
            inputs = [stage_inputs(poses[i], q_warps[i].K, s_Ks[i], s_poses[i], n, size, match)
                      for i in range(k)]
            sm = s_maps[s]
            sm = sm.reshape(k, n_sup, *sm.shape[1:])
            residual, _, conf = self.runners.refine(s, q_maps[s], sm, *stack_grids(inputs))
            if s + 1 in self.cfg.rotation_only_stages:
                residual = residual * np.array([1, 1, 1, 0, 0, 0], residual.dtype)
            for i, x in enumerate(inputs):
                poses[i] = x.apply(residual[i])
                cands[i].pose = q_warps[i].pose_from_crop(poses[i])
                cands[i].stage_poses.append(cands[i].pose)
                cands[i].confidence = _sigmoid(float(conf[i]))

    # ---- whole query ----
    def run(self, prep: PreparedSupport, image: np.ndarray, K: np.ndarray, *,
            top_k: int | None = None, stages: int | None = None,
            prior_pose: np.ndarray | None = None) -> dict:
        """Returns {'detection', 'candidates' (best first), 'timing_ms'}; poses normalised.
        `prior_pose`: one (3,4) or K (K,3,4) normalised poses to refine instead of the
        front end's (a tracker's, an initialiser's)."""
        t0 = time.perf_counter()
        timing = {}
        top_k = top_k or DEFAULT_TOP_K
        stages = self.cfg.stages if stages is None else stages
        stages = min(stages, len(self.runners.refiner_sizes))
        det = None
        if prior_pose is None:
            dets = self.detect(prep, image, self.cfg.detect_peaks)
            timing["detector"] = _ms(t0)
            t1 = time.perf_counter()
            det, selected = dets[0], None
            if len(dets) > 1 or self.cfg.box_search:
                checked, selected = self.verify(prep, image, K, dets)
                det = self.search_box(prep, image, K, checked, selected.view_score)
                if det is not checked:  # the search moved the box: a new crop to select on
                    selected = None
            timing["box_search"] = _ms(t1)
            t1 = time.perf_counter()
            cands = self.select(prep, image, K, det, top_k, selected)
            timing["selector"] = _ms(t1)
        else:  # tracking / external initialiser: one (3,4) prior or K of them (K,3,4)
            priors = np.asarray(prior_pose, float).reshape(-1, 3, 4)
            cands = [Candidate(-1, 0.0, float("nan"), p, [p]) for p in priors]
        t2 = time.perf_counter()
        if stages > 0:
            self.refine(prep, image, K, cands, stages)
        timing["refiner"] = _ms(t2)
        if self.cfg.rank == "consensus":
            order = consensus_order(np.stack([c.pose[:, :3] for c in cands]),
                                    [c.select_logit for c in cands], self.cfg.consensus_deg)
            cands = [cands[i] for i in order]
        timing["total"] = _ms(t0)
        return {"detection": det, "candidates": cands, "timing_ms": timing}

    @staticmethod
    def _upright(prep: PreparedSupport) -> int:
        return int(np.argmin(np.abs(prep.rotations)))


def nearest_views(prep: PreparedSupport, pose: np.ndarray, n: int) -> np.ndarray:
    """The `n` support views whose viewing directions are nearest the camera's of a
    normalised pose, nearest first (the refiner's references)."""
    d = camera_center(pose)
    return np.argsort(-(prep.view_dirs @ (d / np.linalg.norm(d))))[:n]


def crop_evidence(sel: Selection) -> float:
    """How much a query crop looks like the support views, framed as they are: the
    log-sum-exp of the selector's logits.  The detection check and the box search compare
    crops of one query by it."""
    return _logsumexp(sel.logits)


def _ms(t: float) -> float:
    return (time.perf_counter() - t) * 1000.0
