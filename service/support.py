"""The support set: the manifest users upload (JSON) and the in-memory set estimators build from.

The manifest is the one JSON shape shared by support-set folders, `POST /objects`
and the evaluation readers:

    {"id": "ape", "extent": {"center": [x,y,z], "size": [sx,sy,sz]}, "units": "mm",
     "up": [0,0,1]?, "views": [{"image": "000003.jpg", "K": 3x3, "pose": 3x4}]}

`pose` is object -> camera in the object's units.  Images are RGB uint8 arrays.

Every view has a pose, or none has (an *unposed* upload).  An unposed manifest may leave out
`extent` and may give `scale` (one known distance); the service builds its poses
(`service.onboarding`) and stores the posed manifest it made.

A pose's rotation may deviate from a rotation matrix by up to `POSE_TOLERANCE` (the
largest of |R^T R - I| and |det R - 1|): annotations such as BOP LM-O's are stored to a
few digits and reach 0.0096.  Such a rotation is replaced by the nearest rotation (SVD,
`geometry.project_to_so3`) in the support set; the manifest keeps what was uploaded and
`Manifest.pose_deviations` reports by how much each view deviated.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import InitErrorDetails, PydanticCustomError

from .board.spec import BoardSpec
from .geometry import ObjectFrame, estimate_up, make_pose, project_to_so3

ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
MIN_VIEWS = 4
POSE_TOLERANCE = 2e-2  # largest rotation deviation accepted (and projected)
POSE_EXACT = 1e-6  # rotations within this are used as given


def _finite(values, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite values")
    return arr


def check_intrinsics(K) -> np.ndarray:
    """A 3x3 pinhole K with positive finite focals and last row [0, 0, 1]."""
    K = _finite(K, "K")
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got shape {list(K.shape)}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError("K focal lengths (K[0][0], K[1][1]) must be positive")
    if not np.allclose(K[2], [0, 0, 1], atol=1e-6) or abs(K[1, 0]) > 1e-9:
        raise ValueError("K must be upper triangular with last row [0, 0, 1]")
    return K


def rotation_deviation(R) -> float:
    """How far a 3x3 matrix is from a rotation: the largest of |R^T R - I| and |det R - 1|."""
    R = np.asarray(R, dtype=float)
    return float(max(np.abs(R.T @ R - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0)))


def check_pose(pose) -> np.ndarray:
    """A finite 3x4 [R|t] whose R is a rotation within `POSE_TOLERANCE`, returned with R
    replaced by the nearest rotation when it deviates by more than `POSE_EXACT`."""
    P = _finite(pose, "pose")
    if P.shape != (3, 4):
        raise ValueError(f"pose must be 3x4 [R|t], got shape {list(P.shape)}")
    dev = rotation_deviation(P[:, :3])
    if dev > POSE_TOLERANCE:
        raise ValueError(f"pose rotation is not orthonormal with determinant +1: it deviates "
                         f"by {dev:.3g} (largest of |R^T R - I| and |det R - 1|), more than "
                         f"the {POSE_TOLERANCE:g} accepted")
    if dev > POSE_EXACT:
        P = make_pose(project_to_so3(P[:, :3]), P[:, 3])
    return P


class Extent(BaseModel):
    model_config = ConfigDict(extra="forbid")
    center: list[float] | None = Field(None, min_length=3, max_length=3)
    size: list[float] | None = Field(None, min_length=3, max_length=3)
    points: list[list[float]] | None = Field(None, min_length=1)

    @model_validator(mode="after")
    def _one_form(self) -> Extent:
        if self.points is not None:
            pts = _finite(self.points, "extent.points")
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise ValueError("extent.points must be a list of [x, y, z]")
        elif self.center is None or self.size is None:
            raise ValueError("extent needs either center and size, or points")
        else:
            _finite(self.center, "extent.center")
            if np.any(_finite(self.size, "extent.size") <= 0):
                raise ValueError("extent.size must be positive")
        return self


class ViewSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    image: str = Field(min_length=1, max_length=255)
    K: list[list[float]]
    pose: list[list[float]] | None = Field(
        None, description="3x4 object -> camera [R|t]; leave it out in every view to have the "
                          "service estimate the poses")

    @field_validator("image")
    @classmethod
    def _plain_name(cls, v: str) -> str:
        if "/" in v or "\\" in v or v in (".", "..") or "\x00" in v:
            raise ValueError("image must be a plain file name (no directories)")
        return v

    @field_validator("K")
    @classmethod
    def _k(cls, v):
        check_intrinsics(v)
        return v

    @field_validator("pose")
    @classmethod
    def _pose(cls, v):
        if v is not None:
            check_pose(v)
        return v


class ScaleSpec(BaseModel):
    """The scale of an unposed upload: the distance between the camera centres of two views
    (e.g. measured between two tripod positions), in the manifest's `units`."""

    model_config = ConfigDict(extra="forbid")
    view_a: str = Field(description="views[].image of the first view")
    view_b: str = Field(description="views[].image of the second view")
    distance: float = Field(gt=0, allow_inf_nan=False,
                            description="distance between the two camera centres, `units`")


def _field_errors(title: str, errors: list[tuple[tuple, str]]) -> ValidationError:
    """A ValidationError whose entries name their own fields (model validators)."""
    return ValidationError.from_exception_data(title, [
        InitErrorDetails(type=PydanticCustomError("manifest_mode", msg), loc=loc, input=None)
        for loc, msg in errors])


class Manifest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: str = Field(pattern=ID_PATTERN)
    extent: Extent | None = Field(
        None, description="required with poses; an unposed upload may leave it out (estimated)")
    units: str = Field("mm", min_length=1, max_length=16,
                       description="units of poses, extent, scale and board; an unposed "
                                   "upload with neither scale nor board is stored in units "
                                   "'sfm'")
    up: list[float] | None = Field(None, min_length=3, max_length=3)
    scale: ScaleSpec | None = Field(None, description="unposed uploads: one known distance")
    board: BoardSpec | None = Field(
        None, description="unposed uploads: the printed ChArUco board in every photo; poses "
                          "come from it, in the board's frame and `units`")
    refine_focal: bool = Field(False, description="unposed uploads: let the reconstruction "
                                                  "refine each view's focal length")
    views: list[ViewSpec] = Field(min_length=MIN_VIEWS)

    @field_validator("up")
    @classmethod
    def _up(cls, v):
        if v is not None and (not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-9):
            raise ValueError("up must be a finite non-zero vector")
        return v

    @model_validator(mode="after")
    def _unique_images(self) -> Manifest:
        names = [v.image for v in self.views]
        if len(set(names)) != len(names):
            raise ValueError("views[].image names must be unique")
        return self

    @model_validator(mode="after")
    def _all_or_no_poses(self) -> Manifest:
        """Every view posed (extent required; scale, board and refine_focal refused) or none
        (a board excludes scale and refine_focal)."""
        posed = [v.pose is not None for v in self.views]
        errors: list[tuple[tuple, str]] = []
        if any(posed) and not all(posed):
            n = sum(posed)
            errors += [(("views", i, "pose"), f"missing while {n} of {len(posed)} views have "
                        "a pose: give every view a pose, or none")
                       for i, p in enumerate(posed) if not p][:8]
        elif all(posed):
            if self.extent is None:
                errors.append((("extent",), "required when the views have poses"))
            if self.scale is not None:
                errors.append((("scale",), "only for uploads without poses"))
            if self.refine_focal:
                errors.append((("refine_focal",), "only for uploads without poses"))
            if self.board is not None:
                errors.append((("board",), "only for uploads without poses"))
        if self.board is not None and self.scale is not None:
            errors.append((("scale",), "not with a board: the board gives the scale"))
        if self.board is not None and self.refine_focal:
            errors.append((("refine_focal",), "not with a board: its poses use the given K"))
        if self.scale is not None:
            names = {v.image for v in self.views}
            for key in ("view_a", "view_b"):
                if getattr(self.scale, key) not in names:
                    errors.append((("scale", key), "names no views[].image"))
            if self.scale.view_a == self.scale.view_b:
                errors.append((("scale", "view_b"), "must differ from view_a"))
        if errors:
            raise _field_errors("Manifest", errors)
        return self

    @property
    def posed(self) -> bool:
        return all(v.pose is not None for v in self.views)

    def poses(self) -> list[np.ndarray]:
        """Every view's pose as the support set uses it (rotations projected, `check_pose`)."""
        if not self.posed:
            raise ValueError("the manifest's views have no poses")
        return [check_pose(v.pose) for v in self.views]

    def pose_deviations(self) -> list[float]:
        """Per view, how far the uploaded rotation was from a rotation (`rotation_deviation`);
        those above `POSE_EXACT` were projected."""
        return [rotation_deviation(np.asarray(v.pose, float)[:, :3]) for v in self.views
                if v.pose is not None]

    def object_frame(self) -> ObjectFrame:
        if self.extent is None:
            raise ValueError("the manifest has no extent")
        up = self.up if self.up is not None else estimate_up(self.poses())
        if self.extent.points is not None:
            return ObjectFrame.from_points(self.extent.points, up)
        return ObjectFrame.from_box(self.extent.center, self.extent.size, up)


@dataclass
class SupportView:
    image: np.ndarray  # HxWx3 RGB uint8
    K: np.ndarray  # 3x3
    pose: np.ndarray  # 3x4 object -> camera, user units
    name: str = ""


@dataclass
class SupportSet:
    id: str
    frame: ObjectFrame
    views: list[SupportView]
    units: str = "mm"
    meta: dict = field(default_factory=dict)

    def normalised_poses(self) -> list[np.ndarray]:
        return [self.frame.normalise_pose(v.pose) for v in self.views]

    def subset(self, indices) -> SupportSet:
        return SupportSet(
            self.id, self.frame, [self.views[i] for i in indices], self.units, dict(self.meta)
        )


def decode_image(data: bytes) -> np.ndarray:
    """Encoded bytes (PNG/JPEG/...) -> RGB uint8; raises ValueError when not decodable."""
    buf = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if img is None:
        raise ValueError("not a decodable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_image(path: str | Path) -> np.ndarray:
    return decode_image(Path(path).read_bytes())


def support_set_from_manifest(manifest: Manifest, images: dict[str, np.ndarray]) -> SupportSet:
    """Pair a validated manifest with decoded images (keyed by `views[].image`)."""
    missing = [v.image for v in manifest.views if v.image not in images]
    if missing:
        raise ValueError(f"no image for views: {missing[:5]}")
    views = [SupportView(images[v.image], np.asarray(v.K, float), pose, v.image)
             for v, pose in zip(manifest.views, manifest.poses(), strict=True)]
    return SupportSet(manifest.id, manifest.object_frame(), views, manifest.units)


def load_support_folder(folder: str | Path) -> SupportSet:
    """A support-set folder: `manifest.json` plus the images it names."""
    folder = Path(folder)
    manifest = Manifest.model_validate(json.loads((folder / "manifest.json").read_text()))
    images = {v.image: read_image(folder / v.image) for v in manifest.views}
    return support_set_from_manifest(manifest, images)


def manifest_for(support: SupportSet, image_names: list[str] | None = None) -> Manifest:
    """The manifest that describes `support` (extent as the frame's bounding box of the sphere)."""
    names = image_names or [v.name or f"{i:06d}.png" for i, v in enumerate(support.views)]
    half = support.frame.diameter / np.sqrt(3.0)
    return Manifest(
        id=support.id,
        units=support.units,
        up=support.frame.up.tolist(),
        extent=Extent(center=support.frame.center.tolist(), size=[half] * 3),
        views=[
            ViewSpec(image=n, K=v.K.tolist(), pose=v.pose.tolist())
            for n, v in zip(names, support.views, strict=True)
        ],
    )


def write_support_folder(
    support: SupportSet, folder: str | Path, box: tuple[list[float], list[float]] | None = None
) -> Path:
    """Write `support` as a support-set folder (PNG images); `box` keeps an exact extent."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = [
        Path(v.name).stem + ".png" if v.name else f"{i:06d}.png"
        for i, v in enumerate(support.views)
    ]
    manifest = manifest_for(support, names)
    if box is not None:
        manifest.extent = Extent(center=list(box[0]), size=list(box[1]))
    for n, v in zip(names, support.views, strict=True):
        cv2.imwrite(str(folder / n), cv2.cvtColor(v.image, cv2.COLOR_RGB2BGR))
    (folder / "manifest.json").write_text(manifest.model_dump_json(indent=1, exclude_none=True))
    return folder
