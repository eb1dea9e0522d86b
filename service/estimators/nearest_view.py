"""Nearest support view: template detection + crop retrieval + the design §4 initial pose.

A classical, training-free baseline for the learned pipeline (detector ->
selector -> initial pose, no refiner):

1. **Prepare** (per object): a 128² look-at crop of every support view
   (`geometry.object_crop` in the normalised frame, up = the frame's up), the
   same crops re-warped in-plane over a set of angles (`CropWarp.rotated`), a
   colour model of the object (log-likelihood ratio of RGB histograms: inner
   part of the projected object sphere vs. the rest of the support images), and
   a descriptor of each crop: HOG cells in a central disk + the crop's
   colour-likelihood layout (a soft silhouette, which is what pins the scale).
2. **Detect**: multi-scale template matching (normalised cross-correlation,
   every window scored against every template in one matrix product:
   `best_correlation`) of the support crops' central HOG cells against the HOG
   cells of the rescaled query (one scale per object size), plus a
   centre-surround colour back-projection term.  Scales span the support
   distances widened by `distance_range`.  The best few peaks over all scales
   are candidates: centre (the crop centre is the projected object
   centre) and scale (object diameter in query px / (0.95·128), the
   `ray_crop` convention).
3. **Select / verify**: for each candidate, the 128² query crop
   `ray_crop(K, centre, scale)` is described the same way and compared to
   every (support view, in-plane angle); a local grid search over centre and
   scale maximises similarity (+ detection score), then two finer rounds.  The
   top-K support views (each with its best angle) become candidate poses by
   `geometry.initial_pose`; score = the best cosine similarity.

Angle convention: `angle` is such that `support_warp.rotated(angle)` renders
the support image like the query crop, which is what `initial_pose` assumes.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
from pydantic import Field

from ..colour import backproject, colour_model
from ..geometry import (
    CROP_FILL,
    CROP_SIZE,
    camera_centers,
    farthest_point_sampling,
    initial_pose,
    object_crop,
    project_points,
    ray_crop,
)
from ..support import SupportSet
from .base import Candidate, Estimator, EstimatorOptions, EstimatorParams, PoseEstimate, register

_CELL = 8  # HOG cell size (pixels of the 64² working crop)
_BINS = 9  # unsigned orientation bins
_WORK = 64  # crops are described at 64² -> 8 x 8 cells
_NCELLS = _WORK // _CELL
_TMPL_CELLS = 6  # detection templates: the central 6 x 6 cells


def _gray(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def _cell_index(h: int, w: int) -> np.ndarray:
    key = (h, w)
    idx = _CELL_INDEX.get(key)
    if idx is None:
        yy, xx = np.indices((h, w))
        idx = ((yy // _CELL) * (w // _CELL) + xx // _CELL).ravel() * _BINS
        if len(_CELL_INDEX) < 64:
            _CELL_INDEX[key] = idx
    return idx


_CELL_INDEX: dict[tuple[int, int], np.ndarray] = {}


def hog_cells(gray: np.ndarray) -> np.ndarray:
    """(H/8, W/8, 9) block-normalised histograms of oriented gradients (float32)."""
    g = np.asarray(gray, np.float32)
    h, w = (g.shape[0] // _CELL) * _CELL, (g.shape[1] // _CELL) * _CELL
    g = g[:h, :w]
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=1)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=1)
    mag = cv2.magnitude(gx, gy).ravel()
    ori = ((cv2.phase(gx, gy) % np.pi) * (_BINS / np.pi)).ravel()
    fl = np.floor(ori)
    b0 = fl.astype(np.int64) % _BINS
    w1 = (ori - fl) * mag
    base = _cell_index(h, w)
    n = (h // _CELL) * (w // _CELL) * _BINS
    hist = (np.bincount(base + b0, mag - w1, minlength=n)
            + np.bincount(base + (b0 + 1) % _BINS, w1, minlength=n))
    cells = (hist / (_CELL * _CELL)).reshape(h // _CELL, w // _CELL, _BINS).astype(np.float32)
    energy = (cells ** 2).sum(-1)
    block = cv2.boxFilter(energy, -1, (3, 3), normalize=True, borderType=cv2.BORDER_REFLECT)
    cells = cells / (np.sqrt(block)[..., None] + 1.0)
    return np.minimum(cells, 0.5).astype(np.float32)


def best_correlation(cells: np.ndarray, templates: np.ndarray, size: int) -> np.ndarray:
    """(H - size + 1, W - size + 1) the largest correlation (`cv2.TM_CCORR`) of any template
    with each size x size window of the (H, W, C) cells; `templates` (size * size * C, n)
    holds one raveled template per column.  One matrix product over all windows, where
    `cv2.matchTemplate` would take a pass per template."""
    win = np.lib.stride_tricks.sliding_window_view(cells, (size, size, cells.shape[2]))[:, :, 0]
    nh, nw = win.shape[:2]
    return (win.reshape(nh * nw, -1) @ templates).max(1).reshape(nh, nw)


def _disk_cells(radius_frac: float) -> np.ndarray:
    c = (np.arange(_NCELLS) + 0.5) / _NCELLS * 2.0 - 1.0
    yy, xx = np.meshgrid(c, c, indexing="ij")
    return (xx ** 2 + yy ** 2 <= radius_frac ** 2).astype(np.float32)


def extent_corners(support: SupportSet) -> np.ndarray:
    """(8,3) corners of the cube inscribed in the object sphere, normalised frame.

    The support set keeps only the sphere (centre, diameter) of the user's
    extent, so this cube stands in for the user's box.
    """
    h = 1.0 / np.sqrt(3.0)
    return np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])


def projected_box(K: np.ndarray, pose_n: np.ndarray, corners_n: np.ndarray) -> np.ndarray | None:
    """[x0, y0, x1, y1] of the projected corners (normalised pose), None behind the camera."""
    pts_cam = corners_n @ pose_n[:, :3].T + pose_n[:, 3]
    if np.any(pts_cam[:, 2] <= 1e-6):
        return None
    uv = project_points(K, pose_n, corners_n)
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


class NearestViewOptions(EstimatorParams):
    """Options of `nearest-view` (defaults tuned on LM-O)."""

    angles_deg: tuple[float, ...] = Field(
        tuple(float(a) for a in range(-90, 91, 10)), min_length=1,
        description="in-plane angles tried, degrees")
    n_templates: int = Field(
        32, ge=1, description="support crops used for detection (the first of an FPS order)")
    scale_step: float = Field(0.25, gt=0, le=2, allow_inf_nan=False,
                              description="log2 step between detection scales")
    distance_range: float = Field(
        1.4, ge=1, allow_inf_nan=False,
        description="query distance prior: the support distances widened by this factor")
    n_candidates: int = Field(5, ge=1, description="detections verified")
    color_weight: float = Field(1.0, ge=0, allow_inf_nan=False,
                                description="weight of the colour term in detection")
    verify_weight: float = Field(
        1.0, ge=0, allow_inf_nan=False,
        description="similarity against detection score when choosing a candidate")
    verify_scales: int = Field(2, ge=0, description="scale steps each side in verification")
    desc_color: float = Field(1.0, ge=0, allow_inf_nan=False,
                              description="weight of the colour layout in the descriptor")
    desc_radius: float = Field(0.8, gt=0, le=1.5, allow_inf_nan=False,
                               description="HOG disk radius, fraction of the crop")


@register("nearest-view")
class NearestViewEstimator(Estimator):
    """Template detection + nearest support crop (with in-plane angle) -> initial pose."""

    Options = NearestViewOptions

    def __init__(self, support: SupportSet, options: EstimatorOptions | None = None) -> None:
        super().__init__(support, options)
        t0 = time.perf_counter()
        self.angles = np.radians(np.asarray(self.params.angles_deg, float))
        self.cell_mask = _disk_cells(self.params.desc_radius)
        self.corners = extent_corners(support)

        frame = support.frame
        poses_n = support.normalised_poses()
        self.warps, self.poses_crop, self.Ks_crop, distances = [], [], [], []
        for view, pose_n in zip(support.views, poses_n, strict=True):
            warp = object_crop(view.K, pose_n, up=frame.up)
            self.warps.append(warp)
            self.poses_crop.append(warp.pose_to_crop(pose_n))
            self.Ks_crop.append(warp.K)
            distances.append(float(np.linalg.norm(pose_n[:, 3])))
        self.distances = np.asarray(distances)

        self.color_lr = colour_model([v.image for v in support.views],
                                     [v.K for v in support.views], poses_n)

        # Selection descriptors of every support crop at every in-plane angle (re-warped
        # from the source image, so rotated crops have no artificial corners inside it).
        descs = []
        for view, warp in zip(support.views, self.warps, strict=True):
            for a in self.angles:
                w = warp.rotated(float(a))
                descs.append(self._describe(w.warp(view.image), w.valid(view.image.shape)))
        self.descs = np.stack(descs).astype(np.float32)  # (n_views * n_angles, D)

        # Detection templates: central HOG cells of the upright crops, FPS order, one
        # raveled template per column (`best_correlation`).
        centers = camera_centers(poses_n)
        k = min(self.params.n_templates, len(poses_n))
        self.template_ids = farthest_point_sampling(centers, k, directions=True)
        lo = (_NCELLS - _TMPL_CELLS) // 2
        templates = []
        for i in self.template_ids:
            crop = self.warps[i].warp(_gray(support.views[i].image))
            cells = hog_cells(cv2.resize(crop, (_WORK, _WORK), interpolation=cv2.INTER_AREA))
            t = cells[lo:lo + _TMPL_CELLS, lo:lo + _TMPL_CELLS]
            t = t - t.mean()
            templates.append((t / (np.linalg.norm(t) + 1e-6)).astype(np.float32).ravel())
        self._template_matrix = np.stack(templates, axis=1)

        self.build_ms = (time.perf_counter() - t0) * 1000.0

    # -- descriptors --------------------------------------------------------------------------

    def _describe(self, crop_rgb: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """HOG cells in a central disk + the colour-likelihood layout (object silhouette)."""
        small = cv2.resize(crop_rgb, (_WORK, _WORK), interpolation=cv2.INTER_AREA)
        cells = hog_cells(_gray(small))
        v = cv2.resize(valid, (_NCELLS, _NCELLS), interpolation=cv2.INTER_AREA) > 250
        m = (self.cell_mask * v)[..., None]
        d = ((cells - (cells * m).sum() / max(m.sum() * _BINS, 1.0)) * m).ravel()
        d = d / (np.linalg.norm(d) + 1e-6)
        if self.params.desc_color > 0:
            n = _WORK // 4
            lr = cv2.resize(backproject(self.color_lr, small), (n, n), interpolation=cv2.INTER_AREA)
            vm = cv2.resize(valid, (n, n), interpolation=cv2.INTER_AREA) > 250
            c = ((lr - lr[vm].mean()) * vm).ravel() if vm.any() else np.zeros(n * n, np.float32)
            c = c / (np.linalg.norm(c) + 1e-6)
            d = np.concatenate([d, np.sqrt(self.params.desc_color) * c])
        return d / (np.linalg.norm(d) + 1e-9)

    # -- detection ----------------------------------------------------------------------------

    def _scales(self, K: np.ndarray, shape) -> np.ndarray:
        """Candidate scales: object distance within the support distances' range, widened."""
        f = float(np.sqrt(K[0, 0] * K[1, 1]))
        k = self.params.distance_range
        lo = f * 2.0 / (k * self.distances.max() * CROP_FILL * CROP_SIZE)
        hi = f * 2.0 / (self.distances.min() / k * CROP_FILL * CROP_SIZE)
        # The sphere between ~32 px and twice the image's short side (close-ups overflow it).
        lo = max(lo, 32.0 / (CROP_FILL * CROP_SIZE))
        hi = min(hi, 2.0 * min(shape[:2]) / (CROP_FILL * CROP_SIZE))
        if hi <= lo:
            hi = lo * 1.01
        n = int(np.ceil(np.log2(hi / lo) / self.params.scale_step)) + 1
        return lo * 2.0 ** (np.arange(n) * self.params.scale_step)

    def _detect(self, image: np.ndarray, gray: np.ndarray, K: np.ndarray):
        """Top candidates [(score, centre_px, scale)] over all scales, spatially NMS'ed."""
        T = _TMPL_CELLS
        lr_img = backproject(self.color_lr, image)
        found = []
        for s in self._scales(K, gray.shape):
            r = (_WORK / CROP_SIZE) / s  # rescale so a crop's 128 px become 64 px
            size = (int(round(gray.shape[1] * r)), int(round(gray.shape[0] * r)))
            if min(size) < 2 * _CELL:
                continue
            interp = cv2.INTER_AREA if r < 1 else cv2.INTER_LINEAR
            small = cv2.resize(gray, size, interpolation=interp)
            lr_small = lr_img
            # An object larger than the (rescaled) image still gets a search window: pad.
            need = (T + 2) * _CELL
            px = py = 0
            if size[0] < need or size[1] < need:
                px, py = max(0, need - size[0]) // 2 + 1, max(0, need - size[1]) // 2 + 1
                small = cv2.copyMakeBorder(small, py, py, px, px, cv2.BORDER_CONSTANT, value=0)
                lr_small = cv2.copyMakeBorder(
                    cv2.resize(lr_img, size, interpolation=cv2.INTER_AREA), py, py, px, px,
                    cv2.BORDER_CONSTANT, value=0)
            cells = hog_cells(small)
            ch, cw = cells.shape[:2]
            if ch < T + 2 or cw < T + 2:
                continue
            ones = np.ones((T, T), np.float32)
            wsum = cv2.matchTemplate(cells.sum(-1), ones, cv2.TM_CCORR)
            wsq = cv2.matchTemplate((cells ** 2).sum(-1), ones, cv2.TM_CCORR)
            wnorm = np.sqrt(np.maximum(wsq - wsum ** 2 / (T * T * _BINS), 1e-6))
            score = best_correlation(cells, self._template_matrix, T) / wnorm
            if self.params.color_weight > 0:
                # Centre-surround colour evidence, windows centred like the template window
                # at (y, x) (cells y..y+5): inner 4x4 cells, outer 8x8 cells.
                col = cv2.resize(lr_small, (cw, ch), interpolation=cv2.INTER_AREA)
                inner = cv2.matchTemplate(col, np.ones((4, 4), np.float32), cv2.TM_CCORR) / 16
                inner = inner[1:1 + score.shape[0], 1:1 + score.shape[1]]
                pad = cv2.copyMakeBorder(col, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
                outer = cv2.matchTemplate(pad, np.ones((8, 8), np.float32), cv2.TM_CCORR) / 64
                surround = (64 * outer - 16 * inner) / 48
                score = score + self.params.color_weight * (inner - surround)
            # Local maxima of this scale's map.
            peaks = (score >= cv2.dilate(score, np.ones((3, 3), np.uint8))).nonzero()
            vals = score[peaks]
            for idx in np.argsort(-vals)[: self.params.n_candidates]:
                y, x = peaks[0][idx], peaks[1][idx]
                centre = np.array([(x + T / 2) * _CELL - px, (y + T / 2) * _CELL - py]) / r
                found.append((float(vals[idx]), centre, float(s)))
        found.sort(key=lambda c: -c[0])
        kept = []
        for cand in found:
            diam = cand[2] * CROP_FILL * CROP_SIZE
            if all(np.linalg.norm(cand[1] - k[1]) > 0.4 * max(diam, k[2] * CROP_FILL * CROP_SIZE)
                   for k in kept):
                kept.append(cand)
            if len(kept) >= self.params.n_candidates:
                break
        return kept

    # -- selection ----------------------------------------------------------------------------

    def _similarities(self, image: np.ndarray, K: np.ndarray, centre, scale: float) -> np.ndarray:
        warp = ray_crop(K, centre, scale)
        crop = warp.warp(image)
        valid = warp.valid(image.shape)
        # einsum, not `@`: a BLAS matvec this small is slow when BLAS threads oversubscribe.
        return np.einsum("ij,j->i", self.descs, self._describe(crop, valid).astype(np.float32))

    def _local_search(self, image, K, centre, scale, step_frac: float, step_log2: float,
                      n_scale: int = 1):
        """Best (similarity, sims, centre, scale) on a 3x3 offset x (2n+1) scale grid."""
        best = None
        diam = scale * CROP_FILL * CROP_SIZE
        for ls in step_log2 * np.arange(-n_scale, n_scale + 1):
            s = scale * 2.0 ** ls
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    c = np.asarray(centre, float) + step_frac * diam * np.array([dx, dy])
                    sims = self._similarities(image, K, c, s)
                    v = float(sims.max())
                    if best is None or v > best[0]:
                        best = (v, sims, c, s)
        return best

    # -- public -------------------------------------------------------------------------------

    def candidates(self, image: np.ndarray, K: np.ndarray):
        """The template detector's top candidates [(score, centre_px, scale)]."""
        image = np.asarray(image)
        return self._detect(image, _gray(image), np.asarray(K, float))

    def locate(self, image: np.ndarray, K: np.ndarray, timing: dict[str, float] | None = None,
               cands=None):
        """(similarities (views x angles,), centre px, scale) of the best detection after the
        local search, or None when nothing was detected; `timing` gets detect / select ms.
        `cands`: `candidates(image, K)` when already computed."""
        K = np.asarray(K, float)
        image = np.asarray(image)
        timing = {} if timing is None else timing
        t = time.perf_counter()
        if cands is None:
            cands = self.candidates(image, K)
        timing["detect"] = (time.perf_counter() - t) * 1000.0
        if not cands:
            return None

        t = time.perf_counter()
        best = None
        for det_score, centre, scale in cands:
            v, sims, c, s = self._local_search(image, K, centre, scale, 0.08, 0.15,
                                               self.params.verify_scales)
            v = self.params.verify_weight * v + det_score
            if best is None or v > best[0]:
                best = (v, sims, c, s, det_score)
        _, sims, centre, scale, det_score = best
        for step_frac, step_log2 in ((0.04, 0.07), (0.02, 0.035)):
            _, sims, centre, scale = self._local_search(image, K, centre, scale, step_frac,
                                                        step_log2)
        timing["select"] = (time.perf_counter() - t) * 1000.0
        return sims, centre, scale

    def poses(self, K: np.ndarray, found: tuple, n: int) -> list[tuple[np.ndarray, float, int]]:
        """[(pose in the normalised frame, similarity, support view)] of the `n` most similar
        support views (one in-plane angle each, the best) at a detection `locate` returned."""
        sims, centre, scale = found
        out: list[tuple[np.ndarray, float, int]] = []
        seen: set[int] = set()
        for idx in np.argsort(-sims):
            view, ai = divmod(int(idx), len(self.angles))
            if view in seen:
                continue
            seen.add(view)
            out.append((initial_pose(K, centre, scale, self.poses_crop[view], self.Ks_crop[view],
                                     float(self.angles[ai])), float(sims[idx]), view))
            if len(out) >= n:
                break
        return out

    def estimate(self, image: np.ndarray, K: np.ndarray) -> PoseEstimate:
        K = np.asarray(K, float)
        timing: dict[str, float] = {}
        found = self.locate(image, K, timing)
        if found is None:
            return PoseEstimate(None, 0.0, timing_ms=timing)

        t = time.perf_counter()
        poses = self.poses(K, found, max(1, self.options.top_k))
        box = projected_box(K, poses[0][0], self.corners)
        candidates = [Candidate(self.support.frame.denormalise_pose(pose_n), sim, view)
                      for pose_n, sim, view in poses]
        timing["pose"] = (time.perf_counter() - t) * 1000.0
        timing["total"] = sum(timing.values())
        score = float(np.clip(candidates[0].score, 0.0, 1.0))
        return PoseEstimate(candidates[0].pose, score, box, candidates, timing,
                            [candidates[0].pose])
