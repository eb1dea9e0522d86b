"""Build jobs: an unposed upload becomes a ready object, in a background thread.

One daemon thread per process takes the jobs in order, so the event loop and the query
threads keep answering while a build runs (the heavy parts, onnxruntime and COLMAP, run in
native code).  Each job reads the upload back from the store, reports its stage and progress
into the record's meta (`update_meta`, so every replica sees them), runs
`service.onboarding.build_posed_manifest`, prepares the estimator and stores the posed
object as a new version, ready, only if the upload is still the current version
(`put(expect_version=...)`).  A failure is stored as status "failed" with its reason.

At start the service resumes every object still "building" (a build cut off by a restart
starts again from its stored upload; nothing half-built was ever stored); the fourth
attempt of a build that every restart interrupted fails it instead.  A build that finds its
object replaced or deleted drops its result.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import TYPE_CHECKING

from ..onboarding import BuildFailed, build_posed_manifest
from ..store import ObjectChanged, ObjectNotFound, ObjectRecord, StoreUnavailable
from ..store.filesystem import utc_now
from ..support import Manifest
from .objects import store_posed
from .problems import ApiProblem

if TYPE_CHECKING:
    from .state import Service

log = logging.getLogger("service.api")
MAX_ATTEMPTS = 3  # builds resumed after restarts before the build is failed


class _Dropped(Exception):
    """The object being built was replaced or deleted."""


class Builds:
    def __init__(self, svc: Service) -> None:
        self.svc = svc
        self._jobs: queue.Queue[tuple[str, str] | None] = queue.Queue()
        self.running = 0
        self.finished = {"ready": 0, "failed": 0, "dropped": 0}
        self._thread = threading.Thread(target=self._loop, name="cas6d-build", daemon=True)
        self._thread.start()

    @property
    def pending(self) -> int:
        return self._jobs.qsize() + self.running

    def submit(self, record: ObjectRecord) -> None:
        self._jobs.put((record.id, record.version))

    def resume(self) -> None:
        """Submit every stored object whose status is still "building"."""
        found, offset, page = 0, 0, 500
        try:
            while True:
                recs = self.svc.store.list(limit=page, offset=offset)
                for r in recs:
                    if r.status == "building":
                        self.submit(r)
                        found += 1
                if len(recs) < page:
                    break
                offset += page
        except StoreUnavailable as exc:
            log.warning("cannot look for interrupted builds: %s", exc)
            return
        if found:
            log.info("resuming %d interrupted build(s)", found)

    def shutdown(self) -> None:
        self._jobs.put(None)  # a build in progress dies with the process and resumes later

    def _loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            self.running = 1
            try:
                self.finished[self._run(*job)] += 1
            except Exception:  # never lose the thread
                log.exception("build of %s failed unexpectedly", job[0])
            finally:
                self.running = 0

    def _run(self, object_id: str, version: str) -> str:
        svc = self.svc
        try:
            stored = svc.store.load(object_id)
        except ObjectNotFound:
            return "dropped"
        rec = stored.record
        if rec.version != version or rec.status != "building":
            return "dropped"
        t0 = time.perf_counter()
        build = dict(rec.meta.get("build", {}))
        build.update(started_at=utc_now(), attempts=int(build.get("attempts", 0)) + 1)
        if build["attempts"] > MAX_ATTEMPTS:  # each attempt ended with the process
            return self._fail(rec, build, f"the server stopped during each of {MAX_ATTEMPTS} "
                              "attempts of this build; upload it again", t0)

        def progress(stage: str, fraction: float) -> None:
            build.update(stage=stage, progress=round(float(fraction), 3))
            log.info("build %s: %s (%.0f %%)", object_id, stage, 100 * fraction)
            if not svc.store.update_meta(object_id, version, {**rec.meta, "build": build}):
                raise _Dropped

        try:
            progress("reading the upload", 0.01)
            manifest = Manifest.model_validate(stored.manifest)
            images, _ = svc.decode_images(manifest, stored.images)
            result = build_posed_manifest(manifest, images, min_views=svc.settings.min_views,
                                          progress=progress)
            progress("preparing the estimator", 0.8)

            def done() -> dict:
                return {**build, **result.info, "stage": "done", "progress": 1.0,
                        "finished_at": utc_now(), "build_s": round(time.perf_counter() - t0, 2)}

            kept = {v.image: stored.images[v.image] for v in result.manifest.views}
            store_posed(svc, result.manifest, kept, True, expect_version=version, build=done)
        except (_Dropped, ObjectChanged, ObjectNotFound):
            log.info("build %s: the object was replaced or deleted; result dropped", object_id)
            return "dropped"
        except BuildFailed as exc:
            return self._fail(rec, build, exc.reason, t0)
        except ApiProblem as exc:  # images or support set refused by the checks / estimator
            return self._fail(rec, build, exc.detail, t0)
        except StoreUnavailable as exc:
            log.warning("build %s: store unavailable (%s); resumed at the next start",
                        object_id, exc)
            return "dropped"
        except Exception as exc:
            log.exception("build %s failed", object_id)
            return self._fail(rec, build, f"internal error: {type(exc).__name__}: {exc}", t0)
        log.info("build %s: ready in %.1f s", object_id, time.perf_counter() - t0)
        return "ready"

    def _fail(self, rec: ObjectRecord, build: dict, reason: str, t0: float) -> str:
        log.warning("build %s failed: %s", rec.id, reason)
        failed = {**build, "stage": "failed", "reason": reason, "finished_at": utc_now(),
                  "build_s": round(time.perf_counter() - t0, 2)}
        try:
            ok = self.svc.store.update_meta(rec.id, rec.version,
                                            {**rec.meta, "status": "failed", "build": failed})
        except StoreUnavailable as exc:
            log.warning("build %s: cannot store the failure (%s)", rec.id, exc)
            return "dropped"
        return "failed" if ok else "dropped"
