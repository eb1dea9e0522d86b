"""Scene layout: placing objects by pixel + scale, distractors, occluders, and scene rendering.

Placement never re-derives crop geometry: an object seen at pixel `uv` with
detector scale `s` and crop-frame rotation `R` is posed with
`service.geometry.initial_pose` from a canonical support crop (so the pose
is exactly what a perfect detection + selection would produce), and
`apparent_scale` of the result equals `s`.  Larger/smaller instances keep
their image footprint through `rigid_to_similarity` (object and depth scaled
together), which is how occluders sit in front of and distractors behind the
target without changing their apparent size.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.geometry import (
    CROP_FILL,
    CROP_SIZE,
    apparent_scale,
    axis_angle_to_matrix,
    compose,
    crop_intrinsics,
    initial_pose,
    look_at_pose,
    make_pose,
    object_crop,
    project_points,
    random_rotation,
    rigid_to_similarity,
    rot_z,
)

from .augment import CameraStyle, EffectConfig, camera_effects, composite
from .objects import SynthObject
from .render import Instance, Lights, render, silhouette, union_box

_CANON_DIST = 4.0
_CANON = object_crop(crop_intrinsics(500.0, 512), make_pose(np.eye(3), [0.0, 0.0, _CANON_DIST]))


def view_rotation(view_dir: np.ndarray, up: np.ndarray, angle: float = 0.0) -> np.ndarray:
    """Object -> look-at-crop-camera rotation for a camera in direction `view_dir` (object frame)
    with `up` upright, then turned in-plane by `angle` (rot_z convention of the geometry core)."""
    v = np.asarray(view_dir, float)
    R = look_at_pose(v / np.linalg.norm(v) * _CANON_DIST, up=up)[:, :3]
    return rot_z(angle) @ R


def place_on_ray(K: np.ndarray, uv, scale: float, R_crop: np.ndarray) -> np.ndarray:
    """Pose of the unit-sphere object centred on pixel `uv` at detector scale `scale`, whose
    rotation in the (unrotated) ray crop around `uv` is `R_crop`."""
    sp = make_pose(R_crop, [0.0, 0.0, _CANON_DIST])
    return initial_pose(K, uv, scale, sp, _CANON.K, 0.0)


def scaled_instance(obj: SynthObject, pose_unit: np.ndarray, sigma: float) -> Instance:
    """Instance of `obj` scaled by sigma about its centre, with the same image footprint."""
    s, R, t = rigid_to_similarity(pose_unit, sigma)
    return Instance(obj.mesh, make_pose(R, t), s)


def random_view_dirs(rng: np.random.Generator, up: np.ndarray, n: int, sphere: bool = False,
                     elev_deg=(-15.0, 80.0)) -> np.ndarray:
    """(n,3) unit directions (object centre -> camera): uniform on the band of elevations
    `elev_deg` about `up`, or on the whole sphere."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    if sphere:
        d = rng.normal(size=(n, 3))
        return d / np.linalg.norm(d, axis=1, keepdims=True)
    a = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(up, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    sz = rng.uniform(*np.sin(np.radians(elev_deg)), size=n)
    az = rng.uniform(0, 2 * np.pi, size=n)
    c = np.sqrt(1 - sz * sz)
    return ((c * np.cos(az))[:, None] * e1 + (c * np.sin(az))[:, None] * e2
            + sz[:, None] * up)


def random_view_dir(rng: np.random.Generator, up: np.ndarray, sphere: bool = False,
                    elev_deg=(-15.0, 80.0)) -> np.ndarray:
    """One unit direction (object centre -> camera), see `random_view_dirs`."""
    return random_view_dirs(rng, up, 1, sphere, elev_deg)[0]


def _upright(obj_up: np.ndarray, up: np.ndarray, spin: float) -> np.ndarray:
    """Rotation that turns an object by `spin` about its own `obj_up`, then stands it with
    `obj_up` along `up`."""
    a = np.asarray(obj_up, float) / np.linalg.norm(obj_up)
    b = np.asarray(up, float) / np.linalg.norm(up)
    axis = np.cross(a, b)
    sin, cos = float(np.linalg.norm(axis)), float(a @ b)
    if sin > 1e-9:
        align = axis_angle_to_matrix(axis / sin * np.arctan2(sin, cos))
    elif cos > 0:
        align = np.eye(3)
    else:  # opposite: half a turn about an axis perpendicular to both
        p = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        align = axis_angle_to_matrix(p / np.linalg.norm(p) * np.pi)
    return align @ axis_angle_to_matrix(a * spin)


@dataclass
class Surroundings:
    """Other objects fixed around the target in the target's own (normalised) frame: one
    static scene that every support view and query of an object group is photographed in,
    as in a BOP capture, where the objects next to the target keep their 3D places from
    view to view.  `poses[i]` maps object i's frame into the target's; `scales[i]` sizes it.
    """

    objects: list
    poses: list  # (3,4) each: surrounding object -> target frame
    scales: list

    def instances(self, target_pose: np.ndarray, near: float = 0.3) -> list[tuple]:
        """(object, Instance) of each surrounding object seen by a camera in which the target
        has pose `target_pose`; those within `near` of the camera (or behind it) left out."""
        out = []
        for obj, p, s in zip(self.objects, self.poses, self.scales, strict=True):
            pose = compose(target_pose, p)
            if pose[2, 3] - s > near:
                out.append((obj, Instance(obj.mesh, pose, float(s))))
        return out

    def __len__(self) -> int:
        return len(self.objects)


def random_surroundings(rng: np.random.Generator, up: np.ndarray, others: list[SynthObject],
                        count: tuple[int, int] = (2, 4)) -> Surroundings:
    """2-4 objects standing around the target near its equator (about `up`), at gaps of
    0.1-1.2 target radii, sized 2^U(-0.8, 0.3) of it: a tabletop the cameras circle."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    a = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(up, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    n = int(rng.integers(count[0], count[1] + 1))
    base = rng.uniform(0, 2 * np.pi)
    objs, poses, scales = [], [], []
    for i in range(n):
        obj = others[int(rng.integers(len(others)))]
        s = float(2.0 ** rng.uniform(-0.8, 0.3))
        th = base + 2 * np.pi * i / n + rng.uniform(-0.5, 0.5)
        d = 1.0 + s + rng.uniform(0.1, 1.2)
        h = rng.uniform(-0.4, 0.2) + (s - 1.0) * 0.5  # bottoms roughly level
        R = (random_rotation(rng) if rng.random() < 0.25
             else _upright(obj.up, up, rng.uniform(0, 2 * np.pi)))
        objs.append(obj)
        poses.append(make_pose(R, d * (np.cos(th) * e1 + np.sin(th) * e2) + h * up))
        scales.append(s)
    return Surroundings(objs, poses, scales)


@dataclass
class Layout:
    instances: list[Instance]  # index 0 is the target
    roles: list[str]
    object_ids: list[str]
    target_mask: np.ndarray | None = None  # unoccluded target silhouette in the layout camera
    occlusion_goal: float = 0.0
    info: dict = field(default_factory=dict)


def _radius_px(scale: float) -> float:
    return scale * CROP_FILL * CROP_SIZE / 2


def _overlap_search(mt: np.ndarray, mo: np.ndarray, uv0, direction, r_max: float,
                    goal: float) -> float:
    """Shift (px) along `direction` that makes the occluder mask `mo` (drawn at uv0) cover
    `goal` of target mask `mt`; nearest of a 1-D sweep."""
    ys, xs = np.nonzero(mo)
    n_t = max(int(mt.sum()), 1)
    if len(xs) == 0:
        return 0.0
    step = max(1, len(xs) // 4000)
    xs, ys = xs[::step], ys[::step]
    H, W = mt.shape
    best, best_err = 0.0, np.inf
    for d in np.linspace(0.0, r_max, 28):
        dx, dy = direction * d
        x = np.round(xs + dx).astype(int)
        y = np.round(ys + dy).astype(int)
        ok = (x >= 0) & (x < W) & (y >= 0) & (y < H)
        cov = mt[y[ok], x[ok]].sum() * step / n_t
        err = abs(cov - goal)
        if err < best_err:
            best, best_err = float(d), err
    return best


def build_layout(rng: np.random.Generator, K: np.ndarray, size: tuple[int, int],
                 target: SynthObject, target_pose: np.ndarray, others: list[SynthObject], *,
                 n_distractors: int = 2, occluder_prob: float = 0.7, max_occlusion: float = 0.4,
                 around: bool = False, surroundings: Surroundings | None = None) -> Layout:
    """Target + distractors + (maybe) an occluder covering ~U(0.05, max_occlusion) of the target.

    `around=True` puts distractors next to the target (crops); otherwise anywhere in the image.
    Distractors whose footprint overlaps the target are pushed behind it, so occlusion of the
    target comes from the occluder only.  `surroundings` adds the group's static scene as seen
    from this camera (role "surrounding"; these may stand in front of the target).
    """
    W, H = size
    t_inst = Instance(target.mesh, target_pose, 1.0)
    t_uv = project_points(K, target_pose, np.zeros((1, 3)))[0]
    t_s = apparent_scale(K, target_pose)
    t_depth = float(np.linalg.norm(target_pose[:, 3]))
    r_t = _radius_px(t_s)
    lay = Layout([t_inst], ["target"], [target.id])
    if surroundings is not None:
        for obj, inst in surroundings.instances(target_pose):
            lay.instances.append(inst)
            lay.roles.append("surrounding")
            lay.object_ids.append(obj.id)
    pool = others if others else [target]
    for _ in range(n_distractors):
        obj = pool[int(rng.integers(len(pool)))]
        rho = 2.0 ** rng.uniform(-0.6, 0.4)
        r_d = rho * r_t
        if around:
            th = rng.uniform(0, 2 * np.pi)
            uv = t_uv + (r_t + r_d) * rng.uniform(0.55, 1.3) * np.array([np.cos(th), np.sin(th)])
        else:
            uv = np.array([rng.uniform(0, W), rng.uniform(0, H)])
        R = view_rotation(random_view_dir(rng, obj.up, rng.random() < 0.3), obj.up,
                          rng.uniform(-np.pi / 4, np.pi / 4))
        pose = place_on_ray(K, uv, rho * t_s, R)
        D = float(np.linalg.norm(pose[:, 3]))
        if np.linalg.norm(uv - t_uv) < 0.95 * (r_t + r_d):
            sigma = (t_depth + 1.0 + rng.uniform(0.1, 1.5)) / (D - 1.0)  # fully behind
        else:
            sigma = 2.0 ** rng.uniform(-0.4, 0.6) * t_depth / D
            sigma = max(sigma, 0.05 / max(D - 1.0, 1e-3))
        lay.instances.append(scaled_instance(obj, pose, sigma))
        lay.roles.append("distractor")
        lay.object_ids.append(obj.id)
    if rng.random() < occluder_prob and max_occlusion > 0 and t_depth > 1.5:
        obj = pool[int(rng.integers(len(pool)))]
        goal = rng.uniform(0.05, max_occlusion)
        rho = 2.0 ** rng.uniform(-1.0, 0.0)
        R = random_rotation(rng)
        pose0 = place_on_ray(K, t_uv, rho * t_s, R)
        D0 = float(np.linalg.norm(pose0[:, 3]))
        frac = rng.uniform(0.4, 0.9)
        sigma = frac * (t_depth - 1.0) / (D0 + 1.0)  # whole occluder sphere in front of target's
        mt = silhouette(K, size, t_inst)
        mo = silhouette(K, size, scaled_instance(obj, pose0, sigma))
        th = rng.uniform(0, 2 * np.pi)
        direction = np.array([np.cos(th), np.sin(th)])
        d = _overlap_search(mt, mo, t_uv, direction, 1.3 * (r_t + rho * r_t), goal)
        pose = place_on_ray(K, t_uv + d * direction, rho * t_s, R)
        D = float(np.linalg.norm(pose[:, 3]))
        sigma = min(sigma, frac * (t_depth - 1.0) / (D + 1.0))
        lay.instances.append(scaled_instance(obj, pose, sigma))
        lay.roles.append("occluder")
        lay.object_ids.append(obj.id)
        lay.target_mask = mt
        lay.occlusion_goal = float(goal)
    return lay


@dataclass
class SceneImage:
    image: np.ndarray  # (H,W,3) uint8
    ids: np.ndarray  # (H,W) int16 instance index per pixel, -1 background
    depth: np.ndarray  # (H,W) float32, 0 background
    target_full: np.ndarray  # (H,W) bool: unoccluded target silhouette
    visib_fract: float


def render_layout(rng: np.random.Generator, K: np.ndarray, size: tuple[int, int], layout: Layout,
                  lights: Lights, background: np.ndarray, *, effects: EffectConfig | None = None,
                  style: CameraStyle | None = None) -> SceneImage:
    r = render(K, size, layout.instances, lights)
    img = composite(r.rgb, r.ids, background, bbox=union_box(r.bboxes))
    out = camera_effects(rng, img, effects, style)
    if "occluder" not in layout.roles and "surrounding" not in layout.roles:
        full = r.ids == 0  # distractors never overlap the target unless fully behind it
    elif layout.target_mask is not None and layout.target_mask.shape == r.ids.shape:
        full = layout.target_mask
    else:
        full = silhouette(K, size, layout.instances[0])
    vis = float((r.ids == 0).sum()) / max(float(full.sum()), 1.0)
    return SceneImage(out, r.ids, r.depth, full, min(vis, 1.0))
