"""/objects: upload (multipart manifest + images, or a zip archive), list, get, delete."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError

from ..store import ObjectExists, ObjectRecord
from ..support import ID_PATTERN, POSE_EXACT, Manifest
from .deps import require_api_key, svc_of
from .inputs import (
    check_part_names,
    file_part,
    json_part,
    part_bytes,
    read_archive,
    read_form,
    require_multipart,
)
from .openapi_doc import UPLOAD_BODY, errors
from .problems import ApiProblem, pydantic_errors
from .schemas import ExtentInfo, ObjectInfo, ObjectList
from .state import Service

router = APIRouter(dependencies=[Depends(require_api_key)], tags=["objects"])

ObjectId = Path(pattern=ID_PATTERN, max_length=64, description="object id",
                examples=["ape"])
_LOCATION = {"Location": {"description": "URL of the object", "schema": {"type": "string"}}}


def object_info(svc: Service, rec: ObjectRecord) -> ObjectInfo:
    m = rec.meta
    ext = m.get("extent", {})
    return ObjectInfo(
        id=rec.id, num_views=rec.num_views, units=rec.units,
        extent=ExtentInfo(center=ext.get("center", [0.0, 0.0, 0.0]),
                          size=ext.get("size", [0.0, 0.0, 0.0]),
                          diameter=float(m.get("diameter", 0.0)),
                          from_points=bool(ext.get("from_points", False))),
        up=m.get("up", [0.0, 0.0, 1.0]), created_at=rec.created_at, updated_at=rec.updated_at,
        version=rec.version, size_bytes=rec.size_bytes, estimator=m.get("estimator", ""),
        image_names=list(m.get("image_names", [])),
        pose_projected_views=list(m.get("pose_projected_views", [])),
        max_pose_deviation=float(m.get("max_pose_deviation", 0.0)),
        loaded=svc.cache.contains((rec.id, rec.version)))


async def _parse_upload(request: Request, svc: Service) -> tuple[Manifest, dict[str, bytes]]:
    s = svc.settings
    require_multipart(request)
    form = await read_form(request, max_files=s.max_views + 8)
    check_part_names(form, {"manifest", "images", "archive"})
    archives = form.getlist("archive")
    manifests = form.getlist("manifest")
    files = form.getlist("images")
    if archives and (manifests or files):
        raise ApiProblem(400, "send either an archive, or a manifest with images, not both",
                         [("archive", "not allowed together with manifest/images")])
    if len(archives) > 1:
        raise ApiProblem(400, "only one archive part is allowed", [("archive", "duplicated")])
    if archives:
        raw = await part_bytes(file_part(archives[0], "archive"))
        doc, images = read_archive(raw, s.max_body_bytes)
        field_prefix = "archive.manifest.json"
    else:
        if not manifests:
            raise ApiProblem(400, "missing part 'manifest' (or 'archive')",
                             [("manifest", "required part missing")])
        if len(manifests) > 1:
            raise ApiProblem(400, "part 'manifest' given more than once",
                             [("manifest", "duplicated")])
        doc = await json_part(manifests[0], "manifest")
        images = {}
        errs = []
        for f in files:
            name = getattr(f, "filename", None)
            if not isinstance(name, str) or not name:
                errs.append(("images", "each images part must be a file with a filename"))
                continue
            name = name.replace("\\", "/").rsplit("/", 1)[-1]  # some clients send paths
            if name in images:
                errs.append((f"images[{name}]", "file name given more than once"))
                continue
            images[name] = await part_bytes(f)
        if errs:
            raise ApiProblem(400, "bad images parts", errs)
        field_prefix = "manifest"

    try:
        manifest = Manifest.model_validate(doc)
    except ValidationError as exc:
        errs = pydantic_errors(exc, field_prefix)
        raise ApiProblem(422, f"the manifest is invalid ({len(errs)} problem(s))", errs) from exc
    n = len(manifest.views)
    if n < s.min_views or n > s.max_views:
        raise ApiProblem(422, f"{n} views; between {s.min_views} and {s.max_views} are accepted",
                         [(f"{field_prefix}.views",
                           f"{n} views, expected {s.min_views}..{s.max_views}")])
    names = {v.image for v in manifest.views}
    errs = [(f"images[{v.image}]", "missing: the manifest names this image but no file part"
             " has this filename" if not archives else "missing from the archive")
            for v in manifest.views if v.image not in images]
    if not archives:
        errs += [(f"images[{k}]", "unknown: no view in the manifest names this file")
                 for k in images if k not in names]
    if errs:
        raise ApiProblem(422, "support images do not match the manifest's views", errs)
    return manifest, images


def _store_object(svc: Service, manifest: Manifest, images: dict[str, bytes], replace: bool):
    """Worker thread: decode + check, prepare the estimator, write the store, cache."""
    support, sizes = svc.decode_support(manifest, images)
    prepared = svc.prepare(support, "upload")
    frame = support.frame
    deviations = manifest.pose_deviations()
    ext = manifest.extent
    if ext.points is not None:
        pts = np.asarray(ext.points, float)
        extent = {"center": ((pts.min(0) + pts.max(0)) / 2).tolist(),
                  "size": (pts.max(0) - pts.min(0)).tolist(), "from_points": True}
    else:
        extent = {"center": list(ext.center), "size": list(ext.size), "from_points": False}
    meta = {"extent": extent, "diameter": frame.diameter, "up": frame.up.tolist(),
            "estimator": svc.estimator_name, "image_names": [v.image for v in manifest.views],
            "image_sizes": [list(s) for s in sizes],
            "pose_projected_views": [i for i, d in enumerate(deviations) if d > POSE_EXACT],
            "max_pose_deviation": max(deviations)}
    doc = manifest.model_dump(mode="json", exclude_none=True)
    record, created = svc.store.put(doc, {v.image: images[v.image] for v in manifest.views},
                                    svc.support_data(support, sizes), replace=replace, meta=meta)
    svc.cache.put((record.id, record.version), prepared)
    svc.keep_prepared(record, prepared)
    return record, created


async def _upload(request: Request, response: Response, *, replace: bool,
                  path_id: str | None) -> ObjectInfo:
    svc = svc_of(request)
    manifest, images = await _parse_upload(request, svc)
    if path_id is not None and manifest.id != path_id:
        raise ApiProblem(422, f"manifest id {manifest.id!r} differs from the URL's {path_id!r}",
                         [("manifest.id", f"must equal the path id {path_id!r}")])
    if not replace and await run_in_threadpool(svc.store.get, manifest.id) is not None:
        raise _conflict(manifest.id)
    try:
        record, created = await svc.queue.run(_store_object, svc, manifest, images, replace)
    except ObjectExists as exc:
        raise _conflict(exc.object_id) from exc
    response.status_code = 201 if created else 200
    response.headers["Location"] = f"/objects/{record.id}"
    return object_info(svc, record)


def _conflict(object_id: str) -> ApiProblem:
    return ApiProblem(409, f"object {object_id!r} already exists; use PUT /objects/{object_id}"
                      " or ?replace=true to replace it", [("manifest.id", "already exists")])


@router.post(
    "/objects", status_code=201, response_model=ObjectInfo, summary="Upload a support set",
    openapi_extra=UPLOAD_BODY,
    responses={201: {"description": "stored", "headers": _LOCATION},
               200: {"description": "replaced (replace=true)", "model": ObjectInfo,
                     "headers": _LOCATION},
               **errors(400, 401, 409, 413, 415, 422, 503)})
async def create_object(request: Request, response: Response,
                        replace: bool = Query(False, description="replace an existing id")
                        ) -> ObjectInfo:
    return await _upload(request, response, replace=replace, path_id=None)


@router.put(
    "/objects/{object_id}", status_code=201, response_model=ObjectInfo,
    summary="Create or replace a support set", openapi_extra=UPLOAD_BODY,
    responses={201: {"description": "created", "headers": _LOCATION},
               200: {"description": "replaced", "model": ObjectInfo, "headers": _LOCATION},
               **errors(400, 401, 413, 415, 422, 503)})
async def put_object(request: Request, response: Response,
                     object_id: str = ObjectId) -> ObjectInfo:
    return await _upload(request, response, replace=True, path_id=object_id)


@router.get("/objects", response_model=ObjectList, summary="List objects",
            responses=errors(401, 422, 503))
def list_objects(request: Request, limit: int = Query(100, ge=1, le=1000),
                 offset: int = Query(0, ge=0, le=10**9)) -> ObjectList:
    svc = svc_of(request)
    recs = svc.store.list(limit=limit, offset=offset)
    return ObjectList(objects=[object_info(svc, r) for r in recs], total=svc.store.count(),
                      limit=limit, offset=offset)


@router.get("/objects/{object_id}", response_model=ObjectInfo, summary="Object metadata",
            responses=errors(401, 404, 422, 503))
def get_object(request: Request, object_id: str = ObjectId) -> ObjectInfo:
    svc = svc_of(request)
    rec = svc.store.get(object_id)
    if rec is None:
        raise not_found(object_id)
    return object_info(svc, rec)


@router.delete("/objects/{object_id}", status_code=204, summary="Delete an object",
               response_class=Response, responses={204: {"description": "deleted"},
                                                   **errors(401, 404, 422, 503)})
def delete_object(request: Request, object_id: str = ObjectId) -> Response:
    svc = svc_of(request)
    if not svc.store.delete(object_id):
        raise not_found(object_id)
    svc.cache.evict(object_id)  # the store dropped its kept preparation too
    return Response(status_code=204)


def not_found(object_id: str) -> ApiProblem:
    return ApiProblem(404, f"no object {object_id!r}", [("path.object_id", "unknown object")])
