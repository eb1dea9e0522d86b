"""Request-part and response models of the HTTP API (they generate openapi.yaml)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from ..support import POSE_EXACT, POSE_TOLERANCE, check_intrinsics, check_pose

Matrix = list[list[float]]


# ----------------------------------------------------------------------------------- requests
class Camera(BaseModel):
    """JSON part `camera` of a pose request."""

    model_config = ConfigDict(extra="forbid")
    K: Matrix = Field(description="3x3 pinhole intrinsics [[fx,0,cx],[0,fy,cy],[0,0,1]], pixels")

    @field_validator("K")
    @classmethod
    def _k(cls, v):
        check_intrinsics(v)
        return v


class PoseOptions(BaseModel):
    """Optional JSON part `options` of a pose request."""

    model_config = ConfigDict(extra="forbid")
    top_k: int | None = Field(None, ge=1, le=64, description="candidate poses to refine / return")
    stages: int | None = Field(None, ge=0, le=8, description="refinement stages (learned one)")
    prior_pose: Matrix | None = Field(
        None, description="3x4 object->camera pose of the previous frame (tracking), user units")
    overlay: bool = Field(False, description="also return a PNG with the 3D box and axes drawn")

    @field_validator("prior_pose")
    @classmethod
    def _prior(cls, v):
        return None if v is None else check_pose(v).tolist()


# ----------------------------------------------------------------------------------- objects
class ExtentInfo(BaseModel):
    center: list[float] = Field(description="box centre, object frame, user units")
    size: list[float] = Field(description="box size (x, y, z), user units")
    diameter: float = Field(description="diameter of the sphere around the box (user units)")
    from_points: bool = Field(False, description="derived from an uploaded point cloud")


class BuildInfo(BaseModel):
    """The build job of an upload without poses (`service.onboarding`)."""

    method: str = Field(description="'sfm' (structure from motion) or 'board' (ChArUco)")
    stage: str = Field(description="queued, the step running, done or failed")
    progress: float = Field(ge=0, le=1, description="share of the build done (by stage)")
    reason: str | None = Field(None, description="why the build failed")
    views: int = Field(description="views uploaded")
    registered_views: int | None = Field(None, description="views that got a pose")
    unregistered_views: list[str] = Field(
        [], description="views[].image of the views without a pose (left out of the object)")
    extent_estimated: bool | None = Field(
        None, description="the extent was estimated from the reconstructed points")
    queued_at: str | None = None
    started_at: str | None = None
    finished_at: str | None = None
    build_s: float | None = Field(None, description="seconds the build took")
    attempts: int = Field(0, description="times the build started (a restart starts it again)")
    board_rms_px_median: float | None = Field(
        None, description="board builds: median reprojection error of the board's corners")


class ObjectInfo(BaseModel):
    id: str
    status: Literal["building", "ready", "failed"] = Field(
        "ready", description="ready: posed and prepared (pose queries answered); building: "
                             "a build job is estimating the poses (see build); failed: the "
                             "build stopped (build.reason)")
    build: BuildInfo | None = Field(None, description="uploads without poses only")
    num_views: int
    units: str
    extent: ExtentInfo | None = Field(description="null until the object is ready")
    up: list[float] | None = Field(description="object-frame up axis used for crops; null "
                                               "until the object is ready")
    created_at: str = Field(description="ISO 8601 UTC; kept when the object is replaced")
    updated_at: str
    version: str = Field(description="changes on every upload of this id")
    size_bytes: int = Field(description="stored image bytes")
    estimator: str = Field(description="estimator the object was prepared for at upload")
    image_names: list[str]
    pose_projected_views: list[int] = Field(
        [], description=f"views whose uploaded rotation deviated from a rotation by more than "
                        f"{POSE_EXACT:g} (at most {POSE_TOLERANCE:g} is accepted) and was "
                        f"replaced by the nearest one")
    max_pose_deviation: float = Field(
        0.0, description="the largest deviation of an uploaded rotation: max of "
                         "|R^T R - I| and |det R - 1|")
    loaded: bool = Field(description="a prepared estimator is in this process's memory")


class ObjectList(BaseModel):
    objects: list[ObjectInfo]
    total: int
    limit: int
    offset: int


# ----------------------------------------------------------------------------------- poses
class Pose(BaseModel):
    """Object -> camera (x_cam = R x_obj + t), OpenCV camera, the object's units."""

    R: Matrix = Field(description="3x3 rotation")
    t: list[float] = Field(description="translation (3), object units")
    quaternion_wxyz: list[float] = Field(description="R as a unit quaternion (w, x, y, z), w >= 0")
    matrix: Matrix = Field(description="4x4 homogeneous [R|t; 0 0 0 1]")


class CandidateOut(BaseModel):
    pose: Pose
    score: float
    view_index: int | None = Field(None, description="support view the candidate started from")


class PoseResult(BaseModel):
    object_id: str
    found: bool
    score: float = Field(description="estimator confidence in [0, 1] (estimator-specific)")
    pose: Pose | None = Field(description="null when found is false")
    units: str
    box: list[float] | None = Field(description="[x0, y0, x1, y1] pixels, or null")
    candidates: list[CandidateOut]
    timing_ms: dict[str, float] = Field(
        description="per stage: the estimator's own stages plus queue, decode, prepare, "
                    "estimate, overlay and request (server wall time)")
    estimator: str
    image_size: list[int] = Field(description="[width, height] of the query image")
    overlay_png: str | None = Field(None, description="base64 PNG when options.overlay")


# ----------------------------------------------------------------------------------- ops
class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Ready(BaseModel):
    status: Literal["ready", "not ready"]
    checks: dict[str, str] = Field(description="check -> 'ok' or the reason it failed")


class VersionInfo(BaseModel):
    service: str
    version: str
    estimator: str
    estimators_available: list[str]
    models: dict[str, str | None] | None = Field(
        description="model name -> version from service/models/manifest.json; null if absent")
    model_manifest_version: str | None = None
