"""Storing uploads: a posed one prepared and stored ready, an unposed one stored building.

Both write the store once (atomic).  An unposed upload is stored with its images and
`meta["status"] = "building"`; its build job (`builds`) later stores the posed manifest it
made as a new version, ready, in place of that one (compare-and-set on the version).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from ..onboarding.build import SFM_UNITS
from ..store import ObjectRecord
from ..store.filesystem import utc_now
from ..support import POSE_EXACT, Manifest
from .problems import ApiProblem

if TYPE_CHECKING:
    from .state import Service


def store_posed(svc: Service, manifest: Manifest, images: dict[str, bytes], replace: bool, *,
                expect_version: str | None = None, build: Callable[[], dict] | None = None
                ) -> tuple[ObjectRecord, bool]:
    """Worker thread: decode + check, prepare the estimator, write the store (status ready),
    cache.  For a built object, `build()` (called just before the write) gives what the
    build job did, kept in the record."""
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
    meta = {"status": "ready", "extent": extent, "diameter": frame.diameter,
            "up": frame.up.tolist(), "estimator": svc.estimator_name,
            "image_names": [v.image for v in manifest.views],
            "image_sizes": [list(s) for s in sizes],
            "pose_projected_views": [i for i, d in enumerate(deviations) if d > POSE_EXACT],
            "max_pose_deviation": max(deviations)}
    if build is not None:
        meta["build"] = build()
    doc = manifest.model_dump(mode="json", exclude_none=True)
    record, created = svc.store.put(doc, {v.image: images[v.image] for v in manifest.views},
                                    svc.support_data(support, sizes), replace=replace,
                                    meta=meta, expect_version=expect_version)
    svc.cache.put((record.id, record.version), prepared)
    svc.keep_prepared(record, prepared)
    return record, created


def store_unposed(svc: Service, manifest: Manifest, images: dict[str, bytes], replace: bool
                  ) -> tuple[ObjectRecord, bool]:
    """Worker thread: decode + check the images (422 at once), store the upload as it came
    with status "building"; the caller submits its build job."""
    _, sizes = svc.decode_images(manifest, images)
    meta = {"status": "building", "estimator": svc.estimator_name,
            "image_names": [v.image for v in manifest.views],
            "image_sizes": [list(s) for s in sizes],
            "build": {"method": "board" if manifest.board else "sfm", "stage": "queued",
                      "progress": 0.0,
                      "views": len(manifest.views), "queued_at": utc_now()}}
    doc = manifest.model_dump(mode="json", exclude_none=True)
    if manifest.board is None and manifest.scale is None:
        doc["units"] = SFM_UNITS  # the record shows the units the object will have
    return svc.store.put(doc, {v.image: images[v.image] for v in manifest.views},
                         {"image_sizes": [list(s) for s in sizes]}, replace=replace, meta=meta)


def not_ready(record: ObjectRecord) -> ApiProblem:
    """409 for a pose query (or preview) on an object that is building or failed."""
    build = record.meta.get("build", {})
    if record.status == "building":
        where = f"building: {build.get('stage', 'queued')}, {100 * build.get('progress', 0):.0f} %"
        return ApiProblem(409, f"object {record.id!r} is still building its poses; retry when "
                          f"GET /objects/{record.id} says ready", [("path.object_id", where)],
                          slug="object-not-ready", title="Object not ready",
                          headers={"Retry-After": "5"})
    reason = build.get("reason", "unknown")
    return ApiProblem(409, f"object {record.id!r} failed to build: {reason}; upload it again",
                      [("path.object_id", f"failed: {reason}")], slug="object-not-ready",
                      title="Object not ready")
