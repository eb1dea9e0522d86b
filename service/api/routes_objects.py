"""/objects: upload (multipart manifest + images, or a zip archive), list, get, delete."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from ..onboarding.build import upload_problems
from ..overlay import encode_png
from ..preview import contact_sheet
from ..store import ObjectExists, ObjectRecord
from ..support import ID_PATTERN, Manifest, decode_image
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
from .objects import not_ready, store_posed, store_unposed
from .openapi_doc import UPLOAD_BODY, errors
from .problems import ApiProblem, pydantic_errors
from .schemas import BuildInfo, ExtentInfo, ObjectInfo, ObjectList
from .state import Service

router = APIRouter(dependencies=[Depends(require_api_key)], tags=["objects"])

ObjectId = Path(pattern=ID_PATTERN, max_length=64, description="object id",
                examples=["ape"])
_LOCATION = {"Location": {"description": "URL of the object", "schema": {"type": "string"}}}
_ACCEPTED = {202: {"description": "accepted without poses: a build job estimates them; GET "
                                  "Location shows its status (building, ready, failed)",
                   "model": ObjectInfo, "headers": _LOCATION}}


def object_info(svc: Service, rec: ObjectRecord) -> ObjectInfo:
    m = rec.meta
    ext = m.get("extent")
    ready = rec.status == "ready"
    return ObjectInfo(
        id=rec.id, status=rec.status,
        build=BuildInfo.model_validate(m["build"]) if "build" in m else None,
        num_views=rec.num_views, units=rec.units,
        extent=ExtentInfo(center=ext.get("center", [0.0, 0.0, 0.0]),
                          size=ext.get("size", [0.0, 0.0, 0.0]),
                          diameter=float(m.get("diameter", 0.0)),
                          from_points=bool(ext.get("from_points", False)))
        if ready and ext is not None else None,
        up=m.get("up", [0.0, 0.0, 1.0]) if ready else None,
        created_at=rec.created_at, updated_at=rec.updated_at,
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
    errs = upload_problems(manifest)
    if errs:
        raise ApiProblem(422, "this upload without poses cannot be built here", errs)
    return manifest, images


async def _upload(request: Request, response: Response, *, replace: bool,
                  path_id: str | None) -> ObjectInfo:
    svc = svc_of(request)
    manifest, images = await _parse_upload(request, svc)
    if path_id is not None and manifest.id != path_id:
        raise ApiProblem(422, f"manifest id {manifest.id!r} differs from the URL's {path_id!r}",
                         [("manifest.id", f"must equal the path id {path_id!r}")])
    if not replace and await run_in_threadpool(svc.store.get, manifest.id) is not None:
        raise _conflict(manifest.id)
    store = store_posed if manifest.posed else store_unposed
    try:
        record, created = await svc.queue.run(store, svc, manifest, images, replace)
    except ObjectExists as exc:
        raise _conflict(exc.object_id) from exc
    if manifest.posed:
        response.status_code = 201 if created else 200
    else:
        svc.builds.submit(record)
        response.status_code = 202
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
                     "headers": _LOCATION}, **_ACCEPTED,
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
               **_ACCEPTED,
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


@router.get("/objects/{object_id}/manifest", response_model=Manifest,
            response_model_exclude_none=True, summary="The stored manifest",
            description="The manifest the object is served from: for an object built from "
                        "photos without poses, the estimated poses, intrinsics, units and "
                        "extent (upload it again as is to reuse them); while building or "
                        "after a failed build, the upload as it came.",
            responses=errors(401, 404, 422, 503))
def get_manifest(request: Request, object_id: str = ObjectId) -> JSONResponse:
    return JSONResponse(svc_of(request).store.load(object_id).manifest)


def _preview_job(svc: Service, object_id: str, views: int, tile: int) -> bytes:
    """Worker thread: the stored support photos (farthest-point order) with the box drawn."""
    stored = svc.store.load(object_id)
    if stored.record.status != "ready":
        raise not_ready(stored.record)
    manifest = Manifest.model_validate(stored.manifest)
    order = stored.support_data.get("fps_order") or list(range(len(manifest.views)))
    chosen = [manifest.views[i] for i in order[:views]]
    images = [decode_image(stored.images[v.image]) for v in chosen]
    ext = stored.record.meta["extent"]
    sheet = contact_sheet(images, [np.asarray(v.K, float) for v in chosen],
                          [np.asarray(v.pose, float) for v in chosen], ext["center"],
                          ext["size"], tile=tile, labels=[v.image for v in chosen])
    return encode_png(sheet)


@router.get("/objects/{object_id}/preview.png", summary="Support photos with the extent drawn",
            description="A PNG grid of up to `views` support photos (farthest-point order), "
                        "each with the object's extent box and axes (x red, y green, z blue) "
                        "drawn at its pose: a check of estimated poses and extent.",
            response_class=Response,
            responses={200: {"content": {"image/png": {"schema": {"type": "string",
                                                                  "format": "binary"}}},
                             "description": "the gallery"},
                       **errors(401, 404, 409, 422, 503)})
async def get_preview(request: Request, object_id: str = ObjectId,
                      views: int = Query(12, ge=1, le=64, description="photos shown"),
                      tile: int = Query(320, ge=64, le=1024, description="tile width, px")
                      ) -> Response:
    svc = svc_of(request)
    png = await svc.queue.run(_preview_job, svc, object_id, views, tile)
    return Response(png, media_type="image/png")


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
