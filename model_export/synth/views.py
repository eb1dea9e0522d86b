"""Synthetic support sets: FPS-ordered posed renders of one object, and their 128² crops.

Cameras are drawn on a view sphere (mostly the upper band around the
object's up, sometimes the whole sphere) at distances U(2.4, 6) radii, then
ordered by `service.geometry.farthest_point_sampling` on viewing directions,
so every prefix is itself spread (design §2).  Each view is a small "photo"
(object spanning 0.75–1.25 × the crop size, a real-photo background, some
clutter, one lighting/white balance per capture session) and its crop is
`object_crop(...).warp(photo)` exactly as the service builds support crops.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from service.geometry import (
    CROP_FILL,
    CROP_SIZE,
    CropWarp,
    camera_center,
    compose,
    crop_intrinsics,
    farthest_point_sampling,
    inplane_angle,
    look_at_pose,
    make_pose,
    object_crop,
    rot_z,
)
from service.support import SupportSet, SupportView

from .augment import CameraStyle, EffectConfig, random_lights
from .objects import SynthObject
from .photos import PhotoBank
from .scene import Surroundings, build_layout, random_view_dirs, render_layout


def view_directions(poses) -> np.ndarray:
    """(N,3) unit directions object centre -> camera (normalised object frame)."""
    c = np.stack([camera_center(p) for p in poses])
    return c / np.linalg.norm(c, axis=1, keepdims=True)


@dataclass
class SupportConfig:
    distance: tuple = (2.4, 6.0)  # camera distance in object radii
    sphere_prob: float = 0.25  # whole view sphere instead of the upper band
    resolution: tuple = (0.75, 1.25)  # object size in the photo / crop size
    margin: float = 1.6  # photo side / (object size in photo)
    roll_deg: float = 4.0
    aim_jitter: float = 0.12  # look-at point offset (object radii)
    clutter_prob: float = 0.4
    max_occlusion: float = 0.25
    effects: EffectConfig = field(default_factory=EffectConfig.mild)


@dataclass
class SupportData:
    """One object's support set (normalised object frame) with its crops, in FPS order."""
    object_id: str
    up: np.ndarray  # (3,) object up (normalised frame)
    images: list  # full support photos, uint8 (h_i, w_i, 3)
    masks: list  # visible object masks (h_i, w_i) bool
    K: np.ndarray  # (N,3,3)
    poses: np.ndarray  # (N,3,4) normalised object -> camera
    crops: np.ndarray  # (N,128,128,3) uint8
    crop_masks: np.ndarray  # (N,128,128) bool
    crop_K: np.ndarray  # (N,3,3)
    crop_poses: np.ndarray  # (N,3,4) object -> crop camera
    visib: np.ndarray  # (N,) visible fraction of the object in each photo
    session_photos: tuple = ()  # PhotoBank indices of the capture's surroundings

    def __len__(self) -> int:
        return len(self.poses)

    def warp(self, i: int, angle: float = 0.0) -> CropWarp:
        w = object_crop(self.K[i], self.poses[i], up=self.up)
        return w.rotated(angle) if angle else w

    def crop(self, i: int, angle: float = 0.0):
        """(image, mask, K, pose) of support crop i turned in-plane by `angle`."""
        w = self.warp(i, angle)
        img = w.warp(self.images[i])
        m = w.warp(self.masks[i].astype(np.uint8), interpolation=cv2.INTER_NEAREST) > 0
        return img, m, w.K, w.pose_to_crop(self.poses[i])

    def directions(self) -> np.ndarray:
        return view_directions(self.poses)

    def to_support_set(self, obj: SynthObject) -> SupportSet:
        """A `service.support.SupportSet` in the object's source units (for pipeline tests)."""
        frame = obj.frame
        views = [SupportView(img, k, frame.denormalise_pose(p), f"{i:06d}.png")
                 for i, (img, k, p) in enumerate(zip(self.images, self.K, self.poses,
                                                     strict=True))]
        return SupportSet(obj.id.replace(":", "_"), frame, views, obj.mesh.units or "units")


def make_support(rng: np.random.Generator, obj: SynthObject, n_views: int, photos: PhotoBank,
                 others: list[SynthObject] | None = None,
                 cfg: SupportConfig | None = None,
                 surroundings: Surroundings | None = None) -> SupportData:
    """`surroundings`: the static scene every view sees (then no per-view clutter)."""
    cfg = cfg or SupportConfig()
    up = obj.up
    sphere = rng.random() < cfg.sphere_prob
    m = max(4 * n_views, 64)
    dirs = random_view_dirs(rng, up, m, sphere)
    dist = rng.uniform(*cfg.distance, m)
    centers = dirs * dist[:, None]
    order = farthest_point_sampling(centers, n_views, directions=True)
    lights_obj = random_lights(rng, up=up)  # one capture session: lights fixed to the object
    style = CameraStyle.random(rng, 0.7)
    # ... and one to three surroundings (photos), seen in different crops as the camera moves
    session_photos = rng.integers(0, len(photos), int(rng.integers(1, 4)))
    images, masks, Ks, poses, visib = [], [], [], [], []
    crops, cmasks, cKs, cposes = [], [], [], []
    for i in order:
        aim = rng.normal(0, cfg.aim_jitter, 3)
        pose = look_at_pose(centers[i], target=aim, up=up)
        pose = compose(make_pose(rot_z(np.radians(rng.normal(0, cfg.roll_deg))), np.zeros(3)),
                       pose)
        u = rng.uniform(*cfg.resolution)
        s_obj = u * CROP_SIZE
        side = int(np.ceil(cfg.margin * s_obj))
        # focal that makes the unit sphere span CROP_FILL * s_obj at this distance
        f = object_crop(crop_intrinsics(1.0, side), pose, size=s_obj).K[0, 0]
        K = crop_intrinsics(f, side)
        K[:2, 2] += rng.normal(0, 0.02 * side, 2)
        clutter = others and rng.random() < cfg.clutter_prob and surroundings is None
        lay = build_layout(rng, K, (side, side), obj, pose, others or [],
                           n_distractors=int(rng.integers(1, 3)) if clutter else 0,
                           occluder_prob=0.5 if clutter else 0.0,
                           max_occlusion=cfg.max_occlusion, around=True,
                           surroundings=surroundings)
        lights = lights_obj.rotated(pose[:, :3])
        bg = photos.background(rng, (side, side), photo=int(rng.choice(session_photos)))
        scene = render_layout(rng, K, (side, side), lay, lights, bg, effects=cfg.effects,
                              style=style)
        mask = scene.ids == 0
        w = object_crop(K, pose, up=up)
        images.append(scene.image)
        masks.append(mask)
        Ks.append(K)
        poses.append(pose)
        visib.append(scene.visib_fract)
        crops.append(w.warp(scene.image))
        cmasks.append(w.warp(mask.astype(np.uint8), interpolation=cv2.INTER_NEAREST) > 0)
        cKs.append(w.K)
        cposes.append(w.pose_to_crop(pose))
    return SupportData(obj.id, np.asarray(up, float), images, masks, np.stack(Ks),
                       np.stack(poses), np.stack(crops), np.stack(cmasks), np.stack(cKs),
                       np.stack(cposes), np.asarray(visib),
                       tuple(int(i) for i in session_photos))


__all__ = ["CROP_FILL", "SupportConfig", "SupportData", "inplane_angle", "make_support",
           "view_directions"]
