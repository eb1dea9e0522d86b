"""POST /objects/{id}/pose: one query image -> the object's 6DoF pose."""

from __future__ import annotations

import base64
import copy
import json
import math
import time

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError

from ..estimators import EstimatorOptions, PoseEstimate
from ..geometry import is_rotation, matrix_to_quat, to_homogeneous
from ..overlay import draw_overlay, encode_png
from ..store import ObjectRecord
from .deps import require_api_key, svc_of
from .inputs import (
    InputError,
    check_part_names,
    check_principal_point,
    decode_checked,
    file_part,
    json_part,
    part_bytes,
    read_form,
    require_multipart,
    single,
)
from .objects import not_ready
from .openapi_doc import POSE_BODY, errors
from .problems import ApiProblem, pydantic_errors
from .routes_objects import ObjectId, not_found
from .schemas import Camera, CandidateOut, Pose, PoseOptions, PoseResult
from .state import Service

router = APIRouter(dependencies=[Depends(require_api_key)], tags=["pose"])


def _finite_pose(pose) -> np.ndarray | None:
    if pose is None:
        return None
    P = np.asarray(pose, float)
    if P.shape != (3, 4) or not np.all(np.isfinite(P)) or not is_rotation(P[:, :3], tol=1e-3):
        return None
    return P


def pose_out(P: np.ndarray) -> Pose:
    return Pose(R=P[:, :3].tolist(), t=P[:, 3].tolist(),
                quaternion_wxyz=matrix_to_quat(P[:, :3]).tolist(),
                matrix=to_homogeneous(P).tolist())


def _score(v) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return 0.0
    return f if math.isfinite(f) else 0.0


def _wants_png(request: Request) -> bool:
    """Accept prefers image/png over JSON (quality values honoured, ties -> JSON)."""
    best = {"json": -1.0, "png": -1.0}
    for item in request.headers.get("accept", "").split(","):
        parts = [p.strip() for p in item.split(";")]
        mt = parts[0].lower()
        q = 1.0
        for p in parts[1:]:
            if p.startswith("q="):
                try:
                    q = float(p[2:])
                except ValueError:
                    q = 0.0
        if mt == "image/png":
            best["png"] = max(best["png"], q)
        elif mt in ("application/json", "application/*", "*/*"):
            best["json"] = max(best["json"], q)
    return best["png"] > 0 and best["png"] > best["json"]


def _estimate_job(svc: Service, record, data: bytes, camera: Camera, opts: PoseOptions,
                  overlay: bool, enqueued: float
                  ) -> tuple[PoseEstimate, dict, np.ndarray | None, tuple[int, int], ObjectRecord]:
    """Worker thread: decode + check, prepare (cache), estimate, overlay.  Also returns the
    record of the object version that answered (newer than `record` when the object was
    replaced meanwhile)."""
    s = svc.settings
    timing = {"queue": (time.perf_counter() - enqueued) * 1000.0}
    t = time.perf_counter()
    try:
        image = decode_checked(data, "image", s.max_image_pixels)
        h, w = image.shape[:2]
        check_principal_point(camera.K, w, h, s.principal_point_tolerance, "camera.K")
    except InputError as exc:
        raise ApiProblem(422, exc.message, [(exc.field, exc.message)]) from exc
    timing["decode"] = (time.perf_counter() - t) * 1000.0

    t = time.perf_counter()
    prepared, record = svc.prepared_for(record)
    timing["prepare"] = (time.perf_counter() - t) * 1000.0

    base = prepared.estimator
    q = copy.copy(base)  # shares the prepared per-object data, own per-query options
    q.options = EstimatorOptions(
        top_k=opts.top_k or base.options.top_k,
        stages=opts.stages if opts.stages is not None else base.options.stages,
        extra=base.params,
        prior_pose=None if opts.prior_pose is None else np.asarray(opts.prior_pose, float))
    K = np.asarray(camera.K, float)
    t = time.perf_counter()
    if getattr(base, "thread_safe", False):
        est = q.estimate(image, K)
    else:
        with prepared.lock:
            est = q.estimate(image, K)
    timing["estimate"] = (time.perf_counter() - t) * 1000.0

    png_img = None
    if overlay:
        t = time.perf_counter()
        ext = record.meta.get("extent", {})
        png_img = draw_overlay(image, K, _finite_pose(est.pose), ext.get("center", [0, 0, 0]),
                               ext.get("size", [0, 0, 0]), detection_box=est.box)
        timing["overlay"] = (time.perf_counter() - t) * 1000.0
    return est, timing, png_img, (w, h), record


@router.post(
    "/objects/{object_id}/pose", response_model=PoseResult, summary="Estimate the object's pose",
    openapi_extra=POSE_BODY,
    responses={200: {"description": "the pose (found=false: not found). With `Accept: image/png`"
                                    " the overlay PNG instead (pose in X-Cas6D-* headers)",
                     "content": {"image/png": {"schema": {"type": "string",
                                                          "format": "binary"}}}},
               **errors(400, 401, 404, 409, 413, 415, 422, 503)})
async def estimate_pose(request: Request, object_id: str = ObjectId):
    t_start = time.perf_counter()
    svc = svc_of(request)
    require_multipart(request)
    form = await read_form(request, max_files=4, max_fields=4)
    check_part_names(form, {"image", "camera", "options"})
    image_part = file_part(single(form, "image", required=True), "image")
    cam_doc = await json_part(single(form, "camera", required=True), "camera")
    opt_part = single(form, "options", required=False)
    opt_doc = await json_part(opt_part, "options") if opt_part is not None else {}
    errs: list[tuple[str, str]] = []
    camera = opts = None
    try:
        camera = Camera.model_validate(cam_doc)
    except ValidationError as exc:
        errs += pydantic_errors(exc, "camera")
    try:
        opts = PoseOptions.model_validate(opt_doc)
    except ValidationError as exc:
        errs += pydantic_errors(exc, "options")
    if errs:
        raise ApiProblem(422, f"invalid camera/options ({len(errs)} problem(s))", errs)
    data = await part_bytes(image_part)

    record = await run_in_threadpool(svc.store.get, object_id)
    if record is None:
        raise not_found(object_id)
    if record.status != "ready":
        raise not_ready(record)
    if svc.before_pose is not None:
        await svc.before_pose(record.id)
    want_png = _wants_png(request)
    est, timing, png_img, (w, h), record = await svc.queue.run(
        _estimate_job, svc, record, data, camera, opts, opts.overlay or want_png,
        time.perf_counter())

    pose = _finite_pose(est.pose)
    png = None
    if png_img is not None:
        t = time.perf_counter()
        png = await run_in_threadpool(encode_png, png_img)
        timing["overlay"] = timing.get("overlay", 0.0) + (time.perf_counter() - t) * 1000.0
    all_timing = {str(k): float(v) for k, v in (est.timing_ms or {}).items()
                  if isinstance(v, (int, float)) and math.isfinite(v)}
    all_timing.update(timing)
    all_timing["request"] = (time.perf_counter() - t_start) * 1000.0
    svc.metrics.observe_timing(all_timing)
    svc.metrics.poses.inc(str(pose is not None).lower())

    box = None
    if pose is not None and est.box is not None:
        b = np.asarray(est.box, float).reshape(-1)
        box = b.tolist() if b.size == 4 and np.all(np.isfinite(b)) else None
    cands = []
    for c in est.candidates or []:
        cp = _finite_pose(c.pose)
        if cp is not None:
            cands.append(CandidateOut(pose=pose_out(cp), score=_score(c.score),
                                      view_index=None if c.view_index is None
                                      else int(c.view_index)))
    score = _score(est.score)
    if want_png:
        headers = {"X-Cas6D-Found": str(pose is not None).lower(),
                   "X-Cas6D-Score": f"{score:.6g}",
                   "X-Cas6D-Units": record.units}
        if pose is not None:
            headers["X-Cas6D-Pose"] = json.dumps(np.round(pose, 9).tolist(), separators=(",", ":"))
        return Response(png, media_type="image/png", headers=headers)
    result = PoseResult(
        object_id=record.id, found=pose is not None, score=score,
        pose=pose_out(pose) if pose is not None else None, units=record.units, box=box,
        candidates=cands, timing_ms=all_timing, estimator=svc.estimator_name,
        image_size=[int(w), int(h)],
        overlay_png=base64.b64encode(png).decode("ascii") if png is not None else None)
    return JSONResponse(result.model_dump(mode="json"))
