"""BOP dataset reader (e.g. `../shared/data/lmo`) and the evaluation split of design §7.

Layout: `<root>/models_info.json` or `<root>/models*/models_info.json`,
`<root>/models_eval/obj_NNNNNN.ply` (metrics only), and per scene
`<root>/<split>/<scene:06d>/{scene_gt,scene_camera,scene_gt_info}.json` with
`rgb/<image:06d>.png|.jpg`.  Poses are model -> camera in mm.  Boxes are converted
from BOP's `[x, y, w, h]` to `[x0, y0, x1, y1] = [x, y, x + w, y + h]` (BOP's w is
max - min of the silhouette's pixel coordinates, so this is the box of the pixel
centres; it may extend past the image).  Some LM-O rotations are off orthonormal by up
to 1e-2, so `pose` holds the nearest rotation (SVD projection) and `pose_raw` the file's.

Support set (design §7): among the annotations with `visib_fract >= 0.7`, the first
N of a farthest-point-sampling order over camera centres relative to the object
centre (the models_info box centre).  Queries: every other annotation of the object.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..geometry import (
    ObjectFrame,
    camera_centers,
    farthest_point_sampling,
    make_pose,
    project_to_so3,
)
from ..metrics import is_symmetric
from ..support import Extent, Manifest, SupportSet, ViewSpec, read_image, support_set_from_manifest
from .ply import read_ply

MIN_VISIB = 0.7


@dataclass(frozen=True)
class BopAnnotation:
    """One annotated object instance in one image."""

    scene_id: int
    image_id: int
    obj_id: int
    inst: int  # index in the image's scene_gt list
    image_path: Path
    K: np.ndarray  # 3x3
    pose: np.ndarray  # 3x4 model -> camera, mm, rotation projected onto SO(3)
    visib_fract: float
    bbox_obj: np.ndarray  # [x0, y0, x1, y1] of the full silhouette
    bbox_visib: np.ndarray  # [x0, y0, x1, y1] of the visible part
    pose_raw: np.ndarray | None = None  # 3x4 as stored in scene_gt.json

    @property
    def name(self) -> str:
        return f"{self.image_id:06d}_{self.inst}{self.image_path.suffix}"

    def read_image(self) -> np.ndarray:
        return read_image(self.image_path)


@dataclass
class BopObject:
    """What the metrics need about one object (model points only for metrics)."""

    obj_id: int
    info: dict  # models_info.json entry
    points: np.ndarray  # (N, 3) models_eval vertices, mm
    box_center: np.ndarray  # (3,) centre of the models_info box
    box_size: np.ndarray  # (3,) size_x/y/z
    diameter: float = field(init=False)
    symmetric: bool = field(init=False)

    def __post_init__(self) -> None:
        self.diameter = float(self.info["diameter"])
        self.symmetric = is_symmetric(self.info)


def _xywh_to_xyxy(b) -> np.ndarray:
    x, y, w, h = (float(v) for v in b)
    return np.array([x, y, x + w, y + h])


def scene_dir(root: str | Path, scene: int, split: str = "test") -> Path:
    return Path(root) / split / f"{int(scene):06d}"


def _image_path(sdir: Path, image_id: int) -> Path:
    for sub, ext in (("rgb", ".png"), ("rgb", ".jpg"), ("gray", ".tif"), ("gray", ".png")):
        p = sdir / sub / f"{image_id:06d}{ext}"
        if p.exists():
            return p
    return sdir / "rgb" / f"{image_id:06d}.png"


def _models_dir(root: Path) -> Path:
    for name in ("models_eval", "models"):
        if (root / name).is_dir():
            return root / name
    raise FileNotFoundError(f"no models_eval/ or models/ under {root}")


def load_models_info(root: str | Path) -> dict[int, dict]:
    root = Path(root)
    for p in (root / "models_info.json", root / "models_eval" / "models_info.json",
              root / "models" / "models_info.json"):
        if p.exists():
            return {int(k): v for k, v in json.loads(p.read_text()).items()}
    raise FileNotFoundError(f"no models_info.json under {root}")


def box_from_info(info: dict) -> tuple[np.ndarray, np.ndarray]:
    """(center, size) of the models_info box: center = min + size / 2."""
    size = np.array([info["size_x"], info["size_y"], info["size_z"]], float)
    mins = np.array([info["min_x"], info["min_y"], info["min_z"]], float)
    return mins + size / 2.0, size


@lru_cache(maxsize=16)
def _model_points(path: str) -> np.ndarray:
    pts = read_ply(path).vertices
    pts.setflags(write=False)
    return pts


def load_object(root: str | Path, obj_id: int) -> BopObject:
    """Models-info entry, box and models_eval vertices of one object."""
    root = Path(root)
    info = load_models_info(root)[int(obj_id)]
    center, size = box_from_info(info)
    pts = _model_points(str(_models_dir(root) / f"obj_{int(obj_id):06d}.ply"))
    return BopObject(int(obj_id), info, pts, center, size)


@lru_cache(maxsize=8)
def _scene_json(sdir: str) -> tuple[dict, dict, dict]:
    d = Path(sdir)
    gt = json.loads((d / "scene_gt.json").read_text())
    cam = json.loads((d / "scene_camera.json").read_text())
    info_p = d / "scene_gt_info.json"
    info = json.loads(info_p.read_text()) if info_p.exists() else {}
    return gt, cam, info


def load_scene_annotations(root: str | Path, scene: int, obj_id: int | None = None,
                           split: str = "test") -> list[BopAnnotation]:
    """All annotations of `obj_id` (all objects when None) in a scene, sorted by image id."""
    sdir = scene_dir(root, scene, split)
    gt, cam, info = _scene_json(str(sdir))
    out = []
    for key in sorted(gt, key=int):
        image_id = int(key)
        K = np.asarray(cam[key]["cam_K"], float).reshape(3, 3)
        infos = info.get(key, [])
        for inst, a in enumerate(gt[key]):
            if obj_id is not None and int(a["obj_id"]) != int(obj_id):
                continue
            gi = infos[inst] if inst < len(infos) else {}
            R = np.asarray(a["cam_R_m2c"], float).reshape(3, 3)
            t = np.asarray(a["cam_t_m2c"], float).reshape(3)
            nan4 = [np.nan] * 4
            out.append(BopAnnotation(
                scene_id=int(scene), image_id=image_id, obj_id=int(a["obj_id"]), inst=inst,
                image_path=_image_path(sdir, image_id), K=K,
                pose=make_pose(project_to_so3(R), t), pose_raw=make_pose(R, t),
                visib_fract=float(gi.get("visib_fract", 1.0)),
                bbox_obj=_xywh_to_xyxy(gi.get("bbox_obj", nan4)),
                bbox_visib=_xywh_to_xyxy(gi.get("bbox_visib", nan4))))
    return out


def fps_order(annotations: list[BopAnnotation], center, k: int | None = None) -> np.ndarray:
    """FPS order (indices into `annotations`) over camera centres relative to `center`."""
    frame = ObjectFrame.from_box(center, (1.0, 1.0, 1.0))
    cams = camera_centers([a.pose for a in annotations], frame)
    return farthest_point_sampling(cams, len(annotations) if k is None else k)


def split_support_queries(annotations: list[BopAnnotation], shots: int, center,
                          min_visib: float = MIN_VISIB, limit: int | None = None,
                          skip: int = 0) -> tuple[list[BopAnnotation], list[BopAnnotation]]:
    """Design §7: support = first `shots` of the FPS order among annotations with
    visib_fract >= `min_visib`; queries = all other annotations (image order), after the
    first `skip` and the first `limit` of the rest when given.  Every prefix of the support
    list is itself spread, so the 16-shot set is the first half of the 32-shot set.  `skip`
    leaves out queries a setting was chosen on, so that the rest measure it held out."""
    if skip < 0:
        raise ValueError(f"skip must be >= 0, got {skip}")
    eligible = [a for a in annotations if a.visib_fract >= min_visib]
    if len(eligible) < shots:
        raise ValueError(f"only {len(eligible)} annotations with visib_fract >= {min_visib}, "
                         f"need {shots}")
    order = fps_order(eligible, center, shots)
    support = [eligible[i] for i in order]
    chosen = {(a.image_id, a.inst) for a in support}
    queries = [a for a in annotations if (a.image_id, a.inst) not in chosen][skip:]
    if limit is not None:
        queries = queries[:limit]
    return support, queries


def support_manifest(obj: BopObject, support: list[BopAnnotation], object_id: str | None = None,
                     up=None) -> Manifest:
    """The manifest a user would upload: the models_info box as extent, mm, up estimated from
    the cameras when not given."""
    return Manifest(
        id=object_id or f"obj_{obj.obj_id:06d}", units="mm",
        up=None if up is None else list(map(float, up)),
        extent=Extent(center=obj.box_center.tolist(), size=obj.box_size.tolist()),
        views=[ViewSpec(image=a.name, K=a.K.tolist(), pose=a.pose.tolist()) for a in support])


def build_support_set(obj: BopObject, support: list[BopAnnotation],
                      object_id: str | None = None, up=None,
                      images: dict[str, np.ndarray] | None = None) -> SupportSet:
    """The support set of `support`'s photos, read from disk unless `images` (keyed by
    annotation name) gives them, e.g. edited copies for a diagnosis."""
    manifest = support_manifest(obj, support, object_id, up)
    if images is None:
        images = {a.name: a.read_image() for a in support}
    s = support_set_from_manifest(manifest, images)
    s.meta.update({"dataset": "bop", "scene": support[0].scene_id if support else None,
                   "obj_id": obj.obj_id, "image_ids": [a.image_id for a in support]})
    return s


@dataclass
class BopTask:
    """Everything needed to evaluate one object at one shot count."""

    obj: BopObject
    support_annotations: list[BopAnnotation]
    queries: list[BopAnnotation]
    support: SupportSet


def prepare_task(root: str | Path, scene: int, obj_id: int, shots: int, *,
                 limit: int | None = None, min_visib: float = MIN_VISIB,
                 split: str = "test", skip: int = 0) -> BopTask:
    obj = load_object(root, obj_id)
    anns = load_scene_annotations(root, scene, obj_id, split)
    if not anns:
        raise ValueError(f"object {obj_id} has no annotations in scene {scene}")
    sup, queries = split_support_queries(anns, shots, obj.box_center, min_visib, limit,
                                         skip)
    return BopTask(obj, sup, queries, build_support_set(obj, sup))
