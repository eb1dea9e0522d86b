"""Training-sample generators for the detector, selector and refiner (Gen6D's recipe, design §6).

Each generator is a callable `gen(index) -> Sample`, deterministic in
`(seed, index)`: consecutive indices are grouped (`group_size`) to share one
target object and its support set (cheap to cache), everything else is drawn
per index.  All poses are of the normalised object (unit sphere, centre 0,
diameter 2) and all geometry goes through `service.geometry`.

* detector: 512² canvas, target at detector scale 2^U(−0.5, 1.2), in-plane
  U(±22.5°), 2–3 distractors, an occluder (0–40 %), photo background; ground
  truth centre / scale (`apparent_scale`) / box; first N support crops.
* selector: 128² `ray_crop` around the true centre, rotated U(±90°) and
  scaled 2^U(±0.3); ground truth nearest support view (viewing direction)
  and in-plane angle (query crop ≈ support crop `.rotated(angle)`).
* refiner: the pose a perturbed detection + selection gives (`initial_pose`
  with a start view among the 16 nearest, scale 2^U(±0.3), in-plane
  U(±15°), centre N(0, 4 px) in crop pixels), the `object_crop` at that pose,
  the 6 nearest support crops aligned in-plane; ground truth pose + delta.
"""

from __future__ import annotations

import dataclasses
import typing
from collections import OrderedDict
from dataclasses import dataclass, field

import cv2
import numpy as np

from service.geometry import (
    CROP_SIZE,
    CropWarp,
    apparent_scale,
    box_corners,
    compose,
    crop_intrinsics,
    grey_outside,
    initial_pose,
    invert,
    look_at_pose,
    object_crop,
    project,
    project_points,
    ray_crop,
    rotation_angle,
    scaled_box,
    transform_points,
)

from .augment import CameraStyle, EffectConfig, camera_effects, random_lights
from .objects import ObjectLibrary, SynthObject, recolor
from .render import Lights
from .scene import (
    Layout,
    Surroundings,
    _radius_px,
    build_layout,
    place_on_ray,
    random_surroundings,
    random_view_dir,
    random_view_dirs,
    render_layout,
    view_rotation,
)
from .views import SupportConfig, SupportData, inplane_angle, make_support, view_directions

MODULES = ("detector", "selector", "refiner")
_MODULE_KEY = {"detector": 101, "selector": 202, "refiner": 303}


@dataclass
class SynthConfig:
    split: str = "train"
    group_size: int = 16  # consecutive samples sharing one target object + support set
    mesh_prob: float = 0.35  # asset meshes vs procedural objects
    plain_prob: float = 0.4  # procedural objects with one plain colour
    recolor_prob: float = 0.2  # asset meshes re-painted plain for a group
    canvas: int = 512  # query image size (detector canvas; selector/refiner source image)
    focal: tuple = (0.7, 1.8)  # query focal / canvas
    # object size in the query / support crop size: 0.41-2 (50-240 px on the 512 canvas).
    # Benchmark-style photos hold small objects (LM-O: 45-120 px in 640x480); the earlier
    # (-0.5, 1.2) left every LM-O object at or below the smallest size trained on.
    query_scale_log2: tuple = (-1.3, 1.0)
    sphere_view_prob: float = 0.1  # query viewpoint from anywhere, not the support band
    distractors: tuple = (2, 3)  # inclusive range
    occluder_prob: float = 0.7
    max_occlusion: float = 0.4
    detector_views: int = 16
    detector_inplane_deg: float = 22.5
    # share of detector queries photographed in the support capture's surroundings (one of
    # its background photos, another crop), as when supports and queries share a scene
    detector_session_bg: float = 0.0
    selector_views: int = 32
    selector_rot_deg: float = 90.0
    selector_scale_log2: float = 0.3
    refiner_support_views: int | tuple = (16, 64)  # per object group, U{16..64} views
    refiner_start: str = "dense"  # start views: "dense" view set (Gen6D) or the "support" set
    refiner_start_views: int = 256  # size of the dense start-view set
    refiner_nearest: int = 16
    refiner_views: int = 6
    refiner_scale_log2: float = 0.3
    refiner_inplane_deg: float = 15.0
    refiner_offset_px: float = 4.0  # std of the centre offset, in query-crop pixels
    refiner_crop_up: bool = False  # True: query crop turned so the object's up points up
    query_roll_deg: float = 30.0  # selector/refiner query in-plane roll range
    emulate_resolution: bool = True  # small objects: render the crop at source resolution
    # refiner: draw the crop's scale over query_scale_log2 and the true scale from it, so the
    # crop's resolution (blur of the low-resolution emulation) says nothing about the scale
    # error; False draws the true scale and perturbs it (near the range's ends, a sharp or a
    # soft crop then tells which way the object's depth is off)
    refiner_scale_from_crop: bool = False
    effects: EffectConfig = field(default_factory=EffectConfig)
    # selector/refiner query crops: camera effects again at crop resolution, after the
    # low-resolution emulation, so blur, noise, JPEG and sharpening vary independently of
    # the source's scale (default: none, and no draws)
    crop_effects: EffectConfig = field(default_factory=EffectConfig.none)
    # refiner: > 0 greys the query crop outside the target's extent box (its vertices'
    # bounding box, scaled by this about its centre) projected at the starting pose, and
    # each support crop outside it at its own pose (an experiment: the runtime reads the
    # crops as photographed); 0: the crops as rendered
    refiner_grey_box: float = 0.0
    # share of object groups photographed in one static scene: 2-4 other objects fixed
    # around the target in its own frame (`scene.Surroundings`), seen by every support view
    # and every query of the group from that camera, as LM-O's supports and
    # queries share one tabletop; the queries' background photo is then one of the capture's
    # own, and their random distractors are left out.  0: independent clutter per image
    shared_surroundings: float = 0.0
    support: SupportConfig = field(default_factory=SupportConfig)
    # diagnostics: the target object of group g is targets[g % len] (mesh ids, e.g.
    # "ply:<path>") instead of a draw from the split; the rest of each scene is unchanged.
    # For measuring a named object's renders, never for training on evaluation objects.
    targets: tuple = ()


# ------------------------------------------------------------------ sample types

@dataclass
class SupportCrops:
    images: np.ndarray  # (N,128,128,3) uint8
    masks: np.ndarray  # (N,128,128) bool, visible object
    K: np.ndarray  # (N,3,3) crop intrinsics
    poses: np.ndarray  # (N,3,4) normalised object -> crop camera
    indices: np.ndarray  # (N,) index in the object's FPS-ordered support set
    angles: np.ndarray  # (N,) in-plane turn applied to each crop (radians; 0 = upright crop)


@dataclass
class DetectorSample:
    image: np.ndarray  # (S,S,3) uint8
    K: np.ndarray  # (3,3)
    pose: np.ndarray  # (3,4) normalised object -> camera
    center: np.ndarray  # (2,) projected object centre, pixels
    scale: float  # apparent_scale(K, pose): diameter along the ray / (0.95·128)
    box: np.ndarray  # (4,) x0,y0,x1,y1 of the full (unoccluded) silhouette, unclipped
    box_visible: np.ndarray  # (4,) of the visible mask (inclusive pixel bounds), -1 if none
    mask: np.ndarray  # (S,S) bool visible target
    visib_fract: float
    distractor_boxes: np.ndarray  # (max_distractors,4), rows of -1 past n_distractors
    n_distractors: int
    support: SupportCrops
    object_id: str
    index: int


@dataclass
class SelectorSample:
    query: np.ndarray  # (128,128,3) uint8 query crop
    query_mask: np.ndarray  # (128,128) bool visible target
    query_K: np.ndarray  # (3,3) crop intrinsics
    query_pose: np.ndarray  # (3,4) normalised object -> query-crop camera
    scale: float  # apparent_scale(query_K, query_pose) (object size vs 0.95·128)
    view_index: int  # nearest support view by viewing direction
    angle: float  # radians: query_pose.R ≈ rot_z(angle) · support.poses[view_index].R
    view_cos: np.ndarray  # (N,) cos between query and support viewing directions
    view_angles: np.ndarray  # (N,) in-plane angle for every support view
    crop_rotation: float  # the U(±90°) turn applied to the query crop
    K_image: np.ndarray  # (3,3) source query camera
    pose_image: np.ndarray  # (3,4) object -> source query camera
    crop_H: np.ndarray  # (3,3) source pixels -> crop pixels
    visib_fract: float
    support: SupportCrops
    object_id: str
    index: int


@dataclass
class RefinerSample:
    query: np.ndarray  # (128,128,3) uint8: object_crop at the perturbed pose
    query_mask: np.ndarray  # (128,128) bool visible target
    query_K: np.ndarray  # (3,3)
    pose_init: np.ndarray  # (3,4) perturbed pose in the query-crop camera
    pose_gt: np.ndarray  # (3,4) true pose in the query-crop camera
    delta: np.ndarray  # (3,4): compose(delta, pose_init) == pose_gt
    start_view: int  # index of the start view (dense set or support set, `refiner_start`)
    K_image: np.ndarray  # (3,3)
    pose_init_image: np.ndarray  # (3,4) in the source query camera
    pose_gt_image: np.ndarray  # (3,4)
    crop_H: np.ndarray  # (3,3) source pixels -> crop pixels
    init_rot_err_deg: float
    visib_fract: float
    support: SupportCrops  # refiner_views nearest to pose_init, aligned in-plane to it
    object_id: str
    index: int


Sample = DetectorSample | SelectorSample | RefinerSample
SAMPLE_TYPES = {"detector": DetectorSample, "selector": SelectorSample, "refiner": RefinerSample}


def to_arrays(sample) -> dict[str, np.ndarray]:
    """Flat dict of numpy arrays (nested `support.*`), for npz shards and tensors."""
    out = {}
    for f in dataclasses.fields(sample):
        v = getattr(sample, f.name)
        if dataclasses.is_dataclass(v):
            out.update({f"{f.name}.{k}": a for k, a in to_arrays(v).items()})
        else:
            out[f.name] = np.asarray(v)
    return out


def from_arrays(cls, arrays: dict[str, np.ndarray]):
    hints = typing.get_type_hints(cls)
    kw = {}
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        if dataclasses.is_dataclass(t):
            pre = f.name + "."
            kw[f.name] = from_arrays(t, {k[len(pre):]: v for k, v in arrays.items()
                                         if k.startswith(pre)})
        elif t is str:
            kw[f.name] = str(arrays[f.name])
        elif t is int:
            kw[f.name] = int(arrays[f.name])
        elif t is float:
            kw[f.name] = float(arrays[f.name])
        else:
            kw[f.name] = np.asarray(arrays[f.name])
    return cls(**kw)


# ------------------------------------------------------------------ helpers

def box_of(points_px: np.ndarray) -> np.ndarray:
    return np.concatenate([points_px.min(0), points_px.max(0)])


def mask_box(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return -np.ones(4)
    return np.array([xs.min(), ys.min(), xs.max(), ys.max()], float)


@dataclass
class _Group:
    target: SynthObject
    others: list
    support: SupportData
    sphere: bool
    start_dirs: np.ndarray  # (M,3) dense viewing directions for refiner start views
    surroundings: Surroundings | None = None  # the group's static scene, if it has one

    @property
    def shared(self) -> bool:
        """Whether queries are photographed in the group's static scene (its surroundings,
        on one of the capture's background photos)."""
        return self.surroundings is not None and bool(self.support.session_photos)


@dataclass
class CropRender:
    image: np.ndarray
    mask: np.ndarray
    full: np.ndarray
    visib: float


class _Generator:
    module = ""

    def __init__(self, seed: int = 0, config: SynthConfig | None = None,
                 library: ObjectLibrary | None = None, *, group_cache: int = 2) -> None:
        self.seed = int(seed)
        self.cfg = config or SynthConfig()
        self.lib = library or ObjectLibrary(self.cfg.split, mesh_prob=self.cfg.mesh_prob,
                                            plain_prob=self.cfg.plain_prob)
        self._groups: OrderedDict[int, _Group] = OrderedDict()
        self._group_cache = group_cache

    @property
    def n_support(self) -> int:
        raise NotImplementedError

    # ---- deterministic randomness
    def _rng(self, *key) -> np.random.Generator:
        return np.random.default_rng([self.seed, _MODULE_KEY[self.module], *map(int, key)])

    def group(self, g: int) -> _Group:
        grp = self._groups.get(g)
        if grp is not None:
            self._groups.move_to_end(g)
            return grp
        rng = self._rng(g, 0)
        tid = self.lib.sample_id(rng)
        target = self.lib.get(tid)
        if not tid.startswith("proc:") and rng.random() < self.cfg.recolor_prob:
            target = recolor(target, rng)
        if self.cfg.targets:  # after the draws above, so the scene's other draws stay put
            target = self.lib.get(self.cfg.targets[g % len(self.cfg.targets)])
        others = []
        while len(others) < 4:
            oid = self.lib.sample_id(rng)
            if oid != tid:
                others.append(self.lib.get(oid))
        surroundings = None
        if self.cfg.shared_surroundings > 0:  # its own stream: the other draws stay put
            scene_rng = self._rng(g, 4)
            if scene_rng.random() < self.cfg.shared_surroundings:
                surroundings = random_surroundings(scene_rng, target.up, others)
        sup_rng = self._rng(g, 1)
        n_sup = self.n_support
        if isinstance(n_sup, tuple):  # a random support-set size per object group
            n_sup = int(sup_rng.integers(n_sup[0], n_sup[1] + 1))
        support = make_support(sup_rng, target, n_sup, self.lib.photos, others,
                               self.cfg.support, surroundings)
        sphere = bool(_support_is_sphere(support))
        start_rng = self._rng(g, 3)
        start_dirs = random_view_dirs(start_rng, target.up, self.cfg.refiner_start_views, sphere)
        grp = _Group(target, others, support, sphere, start_dirs, surroundings)
        self._groups[g] = grp
        if len(self._groups) > self._group_cache:
            self._groups.popitem(last=False)
        return grp

    def __call__(self, index: int):
        index = int(index)
        g = index // self.cfg.group_size
        return self.generate(self.group(g), self._rng(g, 2, index), index)

    def generate(self, grp: _Group, rng: np.random.Generator, index: int):
        raise NotImplementedError

    # ---- shared pieces
    def _query_camera(self, rng) -> np.ndarray:
        S = self.cfg.canvas
        K = crop_intrinsics(S * rng.uniform(*self.cfg.focal), S)
        K[:2, 2] += rng.normal(0, 0.02 * S, 2)
        return K

    def _query_pose(self, rng, K, grp: _Group, scale: float, roll: float) -> np.ndarray:
        S = self.cfg.canvas
        r = _radius_px(scale)
        margin = min(0.6 * r, 0.45 * S)
        uv = rng.uniform(margin, S - margin, 2)
        up = grp.target.up
        view = random_view_dir(rng, up, grp.sphere or rng.random() < self.cfg.sphere_view_prob)
        return place_on_ray(K, uv, scale, view_rotation(view, up, roll))

    def _query_lights(self, rng) -> Lights:
        return random_lights(rng, up=np.array([0.0, -1.0, 0.0]), toward=np.array([0, 0, -1.0]))

    def _render_crop(self, rng, K: np.ndarray, pose: np.ndarray, grp: _Group, w_full: CropWarp,
                     w_low: CropWarp | None, lights: Lights, style: CameraStyle) -> CropRender:
        """Render the query crop `w_full` directly (its own pinhole camera), clutter around the
        target; `w_low` (same rotation, fewer pixels) emulates a low-resolution source."""
        cfg = self.cfg
        size = w_full.size
        pose_c = w_full.pose_to_crop(pose)
        n_distractors = int(rng.integers(cfg.distractors[0], cfg.distractors[1] + 1))
        shared = grp.shared
        lay = build_layout(rng, w_full.K, (size, size), grp.target, pose_c, grp.others,
                           n_distractors=0 if shared else n_distractors,
                           occluder_prob=cfg.occluder_prob, max_occlusion=cfg.max_occlusion,
                           around=True, surroundings=grp.surroundings if shared else None)
        lights_c = lights.rotated(w_full.R_align)
        w = w_low or w_full
        photo = int(rng.choice(grp.support.session_photos)) if shared else None
        bg = self.lib.photos.background(rng, (w.size, w.size), photo=photo)
        scene = render_layout(rng, w.K, (w.size, w.size), lay, lights_c, bg, effects=cfg.effects,
                              style=style)
        full = lay.target_mask if lay.target_mask is not None else None
        if w_low is None:
            img, ids = scene.image, scene.ids
            full = scene.target_full
        else:
            H_up = w_full.H @ np.linalg.inv(w_low.H)
            img = cv2.warpPerspective(scene.image, H_up, (size, size), flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REPLICATE)
            ids = cv2.warpPerspective((scene.ids + 1).astype(np.uint8), H_up, (size, size),
                                      flags=cv2.INTER_NEAREST).astype(np.int16) - 1
            if full is None:
                from .render import silhouette
                full = silhouette(w_full.K, (size, size), lay.instances[0])
        if cfg.crop_effects.active:
            img = camera_effects(rng, img, cfg.crop_effects)
        mask = ids == 0
        return CropRender(img, mask, full, min(float(mask.sum()) / max(float(full.sum()), 1), 1))

    def _low_res(self, make_warp, source_scale: float) -> CropWarp | None:
        """A lower-resolution version of a crop when the source object is smaller than it."""
        if not self.cfg.emulate_resolution or source_scale >= 1.0:
            return None
        r = int(np.clip(round(CROP_SIZE * source_scale), 32, CROP_SIZE))
        return None if r >= CROP_SIZE else make_warp(r)


def grey_box(obj: SynthObject, factor: float) -> np.ndarray:
    """(8, 3) the object's extent box (its normalised vertices' bounding box: what a user
    uploads as the extent) scaled by `factor` about its centre."""
    v = obj.mesh.vertices
    return scaled_box(box_corners((v.min(0) + v.max(0)) / 2, v.max(0) - v.min(0)), factor)


def _support_is_sphere(sup: SupportData) -> bool:
    d = sup.directions() @ (sup.up / np.linalg.norm(sup.up))
    return bool(d.min() < np.sin(np.radians(-20.0)))


def _support_crops(sup: SupportData, idx) -> SupportCrops:
    idx = np.asarray(idx, int)
    return SupportCrops(sup.crops[idx], sup.crop_masks[idx], sup.crop_K[idx], sup.crop_poses[idx],
                        idx, np.zeros(len(idx)))


class DetectorGenerator(_Generator):
    module = "detector"

    @property
    def n_support(self) -> int:
        return self.cfg.detector_views

    def generate(self, grp: _Group, rng, index: int) -> DetectorSample:
        cfg = self.cfg
        S = cfg.canvas
        K = self._query_camera(rng)
        scale = 2.0 ** rng.uniform(*cfg.query_scale_log2)
        roll = np.radians(rng.uniform(-cfg.detector_inplane_deg, cfg.detector_inplane_deg))
        pose = self._query_pose(rng, K, grp, scale, roll)
        nd = int(rng.integers(cfg.distractors[0], cfg.distractors[1] + 1))
        session = grp.support.session_photos
        shared = grp.shared
        nd = 0 if shared else nd
        lay = build_layout(rng, K, (S, S), grp.target, pose, grp.others,
                           n_distractors=nd, occluder_prob=cfg.occluder_prob,
                           max_occlusion=cfg.max_occlusion,
                           surroundings=grp.surroundings if shared else None)
        photo = (int(rng.choice(session)) if shared or (
            session and rng.random() < cfg.detector_session_bg) else None)
        bg = self.lib.photos.background(rng, (S, S), photo=photo)
        scene = render_layout(rng, K, (S, S), lay, self._query_lights(rng), bg,
                              effects=cfg.effects, style=CameraStyle.random(rng))
        mesh = grp.target.mesh
        dboxes = -np.ones((cfg.distractors[1], 4))
        distractors = [inst for inst, role in zip(lay.instances, lay.roles, strict=True)
                       if role == "distractor"]
        for j, inst in enumerate(distractors):
            dboxes[j] = box_of(project(K, transform_points(inst.pose,
                                                           inst.mesh.vertices * inst.scale)))
        mask = scene.ids == 0
        return DetectorSample(
            image=scene.image, K=K, pose=pose,
            center=project_points(K, pose, np.zeros((1, 3)))[0],
            scale=apparent_scale(K, pose),
            box=box_of(project_points(K, pose, mesh.vertices)), box_visible=mask_box(mask),
            mask=mask, visib_fract=scene.visib_fract, distractor_boxes=dboxes, n_distractors=nd,
            support=_support_crops(grp.support, np.arange(cfg.detector_views)),
            object_id=grp.target.id, index=index)


class SelectorGenerator(_Generator):
    module = "selector"

    @property
    def n_support(self) -> int:
        return self.cfg.selector_views

    def generate(self, grp: _Group, rng, index: int) -> SelectorSample:
        cfg = self.cfg
        K = self._query_camera(rng)
        s_img = 2.0 ** rng.uniform(*cfg.query_scale_log2)
        roll = np.radians(rng.uniform(-cfg.query_roll_deg, cfg.query_roll_deg))
        pose = self._query_pose(rng, K, grp, s_img, roll)
        uv = project_points(K, pose, np.zeros((1, 3)))[0]
        s_crop = apparent_scale(K, pose) * 2.0 ** rng.uniform(-cfg.selector_scale_log2,
                                                               cfg.selector_scale_log2)
        alpha = np.radians(rng.uniform(-cfg.selector_rot_deg, cfg.selector_rot_deg))
        w = ray_crop(K, uv, s_crop).rotated(alpha)
        w_low = self._low_res(lambda r: ray_crop(K, uv, s_crop * CROP_SIZE / r, size=r)
                              .rotated(alpha), s_crop)
        cr = self._render_crop(rng, K, pose, grp, w, w_low, self._query_lights(rng),
                               CameraStyle.random(rng))
        pose_c = w.pose_to_crop(pose)
        sup = grp.support
        n = cfg.selector_views
        cos = sup.directions()[:n] @ view_directions([pose])[0]
        angles = np.array([inplane_angle(pose_c[:, :3], sup.crop_poses[i][:, :3])
                           for i in range(n)])
        vi = int(np.argmax(cos))
        return SelectorSample(
            query=cr.image, query_mask=cr.mask, query_K=w.K, query_pose=pose_c,
            scale=apparent_scale(w.K, pose_c), view_index=vi, angle=float(angles[vi]),
            view_cos=cos, view_angles=angles, crop_rotation=float(alpha), K_image=K,
            pose_image=pose, crop_H=w.H, visib_fract=cr.visib,
            support=_support_crops(sup, np.arange(n)), object_id=grp.target.id, index=index)


class RefinerGenerator(_Generator):
    module = "refiner"

    @property
    def n_support(self) -> int:
        return self.cfg.refiner_support_views

    def perturb(self, rng, K: np.ndarray, pose: np.ndarray, grp: _Group,
                scale_log2: float | None = None):
        """Perturbed pose = `initial_pose` from a start view drawn among the `refiner_nearest`
        views nearest to the true viewpoint, from a dense view set (`refiner_start="dense"`,
        as Gen6D draws it from its whole reference database) or from the support set
        (`"support"`), plus in-plane, scale and centre noise (`scale_log2`: the scale's
        log2 error, drawn here when None).
        Returns (pose_init, start_view index, start view crop pose)."""
        cfg = self.cfg
        up = grp.target.up
        if cfg.refiner_start == "support":
            dirs = grp.support.directions()
        elif cfg.refiner_start == "dense":
            dirs = grp.start_dirs
        else:
            raise ValueError(f"refiner_start must be 'dense' or 'support', got {cfg.refiner_start}")
        cos = dirs @ view_directions([pose])[0]
        nearest = np.argsort(-cos, kind="stable")[:cfg.refiner_nearest]
        j = int(nearest[rng.integers(len(nearest))])
        if cfg.refiner_start == "support":
            start_pose, start_K = grp.support.crop_poses[j], grp.support.crop_K[j]
        else:
            start = look_at_pose(dirs[j] * 4.0, up=up)
            w_s = object_crop(K, start, up=up)  # any K: only the crop pose and focal are used
            start_pose, start_K = w_s.pose_to_crop(start), w_s.K
        uv = project_points(K, pose, np.zeros((1, 3)))[0]
        s = apparent_scale(K, pose)
        w = ray_crop(K, uv, s)
        theta = inplane_angle(w.pose_to_crop(pose)[:, :3], start_pose[:, :3])
        c = w.K[:2, 2] + rng.normal(0, cfg.refiner_offset_px, 2)
        uv_p = w.to_source_pixels(c[None])[0]
        if scale_log2 is None:
            scale_log2 = rng.uniform(-cfg.refiner_scale_log2, cfg.refiner_scale_log2)
        s_p = s * 2.0 ** scale_log2
        th_p = theta + np.radians(rng.uniform(-cfg.refiner_inplane_deg, cfg.refiner_inplane_deg))
        return initial_pose(K, uv_p, s_p, start_pose, start_K, th_p), j, start_pose

    def generate(self, grp: _Group, rng, index: int) -> RefinerSample:
        cfg = self.cfg
        sup = grp.support
        K = self._query_camera(rng)
        s_img = 2.0 ** rng.uniform(*cfg.query_scale_log2)
        err = None
        if cfg.refiner_scale_from_crop:  # s_img is the crop's scale; the truth is off by err
            err = rng.uniform(-cfg.refiner_scale_log2, cfg.refiner_scale_log2)
            s_img *= 2.0 ** -err
        roll = np.radians(rng.uniform(-cfg.query_roll_deg, cfg.query_roll_deg))
        pose = self._query_pose(rng, K, grp, s_img, roll)
        pose_p, j, _ = self.perturb(rng, K, pose, grp, err)
        up = grp.target.up if cfg.refiner_crop_up else None
        w = object_crop(K, pose_p, up=up)
        w_low = self._low_res(lambda r: object_crop(K, pose_p, up=up, size=r),
                              apparent_scale(K, pose_p))
        cr = self._render_crop(rng, K, pose, grp, w, w_low, self._query_lights(rng),
                               CameraStyle.random(rng))
        pose_gt = w.pose_to_crop(pose)
        pose_init = w.pose_to_crop(pose_p)
        cos = sup.directions() @ view_directions([pose_p])[0]
        idx = np.argsort(-cos, kind="stable")[:cfg.refiner_views]
        imgs, masks, Ks, poses, angles = [], [], [], [], []
        for k in idx:
            a = inplane_angle(pose_init[:, :3], sup.crop_poses[k][:, :3])
            img, m, Kk, Pk = sup.crop(int(k), a)
            imgs.append(img)
            masks.append(m)
            Ks.append(Kk)
            poses.append(Pk)
            angles.append(a)
        query = cr.image
        if cfg.refiner_grey_box > 0:  # greyed on both sides
            box = grey_box(grp.target, cfg.refiner_grey_box)
            query = grey_outside(query, w.K, pose_init, box)
            imgs = [grey_outside(im, Kk, Pk, box) for im, Kk, Pk in zip(imgs, Ks, poses,
                                                                          strict=True)]
        support = SupportCrops(np.stack(imgs), np.stack(masks), np.stack(Ks), np.stack(poses),
                               idx.astype(int), np.asarray(angles))
        return RefinerSample(
            query=query, query_mask=cr.mask, query_K=w.K, pose_init=pose_init,
            pose_gt=pose_gt, delta=compose(pose_gt, invert(pose_init)), start_view=j,
            K_image=K, pose_init_image=pose_p, pose_gt_image=pose, crop_H=w.H,
            init_rot_err_deg=float(np.degrees(rotation_angle(pose_p[:, :3], pose[:, :3]))),
            visib_fract=cr.visib, support=support, object_id=grp.target.id, index=index)


GENERATORS = {"detector": DetectorGenerator, "selector": SelectorGenerator,
              "refiner": RefinerGenerator}


def make_generator(module: str, seed: int = 0, config: SynthConfig | None = None,
                   library: ObjectLibrary | None = None) -> _Generator:
    """`make_generator("detector", seed)(index)` -> DetectorSample (likewise selector, refiner)."""
    if module not in GENERATORS:
        raise ValueError(f"module must be one of {MODULES}, got {module!r}")
    return GENERATORS[module](seed, config, library)


__all__ = ["DetectorGenerator", "DetectorSample", "GENERATORS", "Layout", "MODULES",
           "RefinerGenerator", "RefinerSample", "SAMPLE_TYPES", "SelectorGenerator",
           "SelectorSample", "SupportCrops", "SynthConfig", "from_arrays", "make_generator",
           "to_arrays"]
