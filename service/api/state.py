"""The per-process service state shared by the routes (`request.app.state.svc`)."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..cascade.manifest import model_dir
from ..estimators import EstimatorOptions, available, build_estimator, estimator_class
from ..estimators.base import EstimatorParams, OptionsError
from ..geometry import camera_centers, farthest_point_sampling
from ..settings import Settings
from ..store import ObjectRecord, ObjectStore, StoreError, open_store
from ..support import Manifest, SupportSet, support_set_from_manifest
from .builds import Builds
from .inputs import InputError, check_principal_point, decode_checked
from .metrics import Metrics
from .objects import not_ready
from .problems import ApiProblem
from .runtime import EstimatorCache, Prepared, WorkQueue

log = logging.getLogger("service.api")


class _VersionMoved(Exception):
    """The store holds a newer version of the object than the record being prepared."""


@dataclass
class Service:
    settings: Settings
    store: ObjectStore | None = None
    cache: EstimatorCache | None = None
    queue: WorkQueue | None = None
    builds: Builds | None = None  # the build jobs of unposed uploads
    metrics: Metrics = field(default_factory=Metrics)
    estimator_error: str | None = None
    estimators: list[str] = field(default_factory=list)
    estimator_params: EstimatorParams | None = None  # the configured options, checked
    # awaited with the object id before each pose job (Ray Serve: multiplexing by object)
    before_pose: Callable[[str], Awaitable[None]] | None = None

    # ------------------------------------------------------------------------- lifecycle
    def start(self) -> None:
        s = self.settings
        self.store = open_store(s.store_backend, s.store, timeout_s=s.store_timeout_s)
        self.cache = EstimatorCache(s.estimator_cache_size, s.cache_bytes)
        self.queue = WorkQueue(s.threads, s.queue_size, s.retry_after_s)
        self.load_estimators()
        m = self.metrics
        m.gauge("cas6d_objects_stored", "objects in the store", lambda: self.store.count())
        m.gauge("cas6d_estimators_cached", "prepared estimators in memory", lambda: len(self.cache))
        m.gauge("cas6d_estimator_cache_hits_total", "estimator cache hits",
                lambda: self.cache.hits, "counter")
        m.gauge("cas6d_estimator_cache_misses_total", "estimator cache misses (builds)",
                lambda: self.cache.misses, "counter")
        m.gauge("cas6d_estimator_cache_bytes", "memory held by the prepared estimators in "
                "memory (CAS6D_CACHE_BYTES bounds it)", lambda: self.cache.nbytes)
        m.gauge("cas6d_estimator_cache_evictions_total", "prepared estimators dropped to keep "
                "the cache within its bounds", lambda: self.cache.evictions, "counter")
        m.gauge("cas6d_work_in_flight", "CPU jobs running or queued", lambda: self.queue.in_flight)
        m.gauge("cas6d_work_capacity", "CPU jobs admitted at once", lambda: self.queue.capacity)
        m.gauge("cas6d_work_rejected_total", "requests refused with 503 (queue full)",
                lambda: self.queue.rejected, "counter")
        m.gauge("cas6d_uptime_seconds", "seconds since start", lambda: time.time() - m.started)
        m.gauge("cas6d_builds_pending", "build jobs of unposed uploads queued or running in "
                "this process", lambda: self.builds.pending)
        m.gauge("cas6d_builds_finished_total", "build jobs finished in this process (ready, "
                "failed or dropped)", lambda: sum(self.builds.finished.values()),
                "counter")

        self.builds = Builds(self)
        self.builds.resume()

    def stop(self) -> None:
        if self.builds is not None:
            self.builds.shutdown()
        if self.queue is not None:
            self.queue.shutdown()
        if self.store is not None:
            self.store.close()

    def load_estimators(self) -> None:
        try:
            self.estimator_params = self.settings.estimator_params()
        except KeyError:
            self.estimators = available()
            self.estimator_error = (f"estimator {self.settings.estimator!r} is not registered;"
                                    f" available: {self.estimators}")
            log.error(self.estimator_error)
            return
        except OptionsError as exc:
            self.estimator_error = f"invalid CAS6D_ESTIMATOR_OPTIONS: {exc}"
            log.error(self.estimator_error)
            return
        except Exception as exc:  # keep serving health/ready; /readyz says why
            self.estimator_error = f"cannot load estimators: {type(exc).__name__}: {exc}"
            log.error(self.estimator_error)
            return
        self.estimators = available()
        self.check_estimator_ready()

    def check_estimator_ready(self) -> str | None:
        """Optional hook: an estimator class may define `check_ready()` (classmethod) that
        raises when its models cannot be loaded; /readyz reports the reason."""
        cls = estimator_class(self.settings.estimator)
        hook = getattr(cls, "check_ready", None)
        if hook is None:
            return None
        try:
            hook()
        except Exception as exc:
            self.estimator_error = (f"estimator {self.settings.estimator!r} not ready: "
                                    f"{type(exc).__name__}: {exc}")
            log.error(self.estimator_error)
            return self.estimator_error
        self.estimator_error = None
        return None

    @property
    def store_name(self) -> str:
        """The store's location for logs (a database URL without its password)."""
        return str(getattr(self.store, "name", None) or getattr(self.store, "root", None)
                   or self.settings.store)

    @property
    def estimator_name(self) -> str:
        return self.settings.estimator

    # ------------------------------------------------------------------------- objects
    def decode_support(self, manifest: Manifest, images: dict[str, bytes]
                       ) -> tuple[SupportSet, list[tuple[int, int]]]:
        """Decode and check every support image; all problems at once as one 422."""
        decoded, sizes = self.decode_images(manifest, images)
        return support_set_from_manifest(manifest, decoded), sizes

    def decode_images(self, manifest: Manifest, images: dict[str, bytes]
                      ) -> tuple[dict[str, np.ndarray], list[tuple[int, int]]]:
        """Every view's image decoded (RGB) and checked, with its (width, height); all
        problems at once as one 422."""
        s = self.settings
        errors: list[tuple[str, str]] = []
        decoded: dict[str, np.ndarray] = {}
        sizes: list[tuple[int, int]] = []
        for i, v in enumerate(manifest.views):
            field_ = f"images[{v.image}]"
            try:
                img = decode_checked(images[v.image], field_, s.max_image_pixels)
                h, w = img.shape[:2]
                check_principal_point(v.K, w, h, s.principal_point_tolerance,
                                      f"manifest.views[{i}].K")
            except InputError as exc:
                errors.append((exc.field, exc.message))
                continue
            decoded[v.image] = img
            sizes.append((w, h))
        if errors:
            raise ApiProblem(422, f"{len(errors)} support image(s) failed the checks", errors)
        return decoded, sizes

    # ------------------------------------------------------------ prepared support kept
    def keep_prepared(self, record: ObjectRecord, prepared: Prepared) -> None:
        """Keep the estimator's per-object preparation in the store, when it has one, so a
        restarted server reads it instead of recomputing it."""
        est = prepared.estimator
        key = type(est).prepared_key()
        if key is None or est.prepared is None:
            return
        try:
            self.store.save_prepared(record.id, record.version, key, est.save_prepared)
        except (OSError, StoreError) as exc:
            log.warning("could not keep the prepared support of %s: %s", record.id, exc)

    def kept_prepared(self, record: ObjectRecord) -> Any:
        """The preparation kept for this object version, or None (none, or unreadable)."""
        cls = estimator_class(self.estimator_name)
        key = cls.prepared_key()
        if key is None:
            return None
        try:
            return self.store.load_prepared(record.id, record.version, key, cls.load_prepared)
        except (OSError, ValueError, KeyError, StoreError) as exc:  # stale format or damaged
            log.warning("ignoring the kept preparation of %s: %s", record.id, exc)
            return None

    def prepare(self, support: SupportSet, trigger: str, prepared_data=None) -> Prepared:
        """Build the configured estimator; failures -> 422 (the support set is unusable).

        `trigger` labels the build metric ("upload", "lazy", "disk"); a kept preparation
        that the estimator would not use (made for other settings) is counted as "stale",
        since the estimator rebuilt it rather than read it."""
        if self.estimator_error:
            raise ApiProblem(503, self.estimator_error, [("estimator", self.estimator_error)],
                             slug="not-ready", title="Service not ready",
                             headers={"Retry-After": str(self.settings.retry_after_s)})
        t0 = time.perf_counter()
        try:
            est = build_estimator(self.estimator_name, support,
                                  EstimatorOptions(top_k=self.settings.default_top_k,
                                                   extra=self.estimator_params,
                                                   prepared=prepared_data))
        except (KeyError, ImportError) as exc:
            raise ApiProblem(503, f"estimator unavailable: {exc}", [("estimator", str(exc))],
                             slug="not-ready", title="Service not ready") from exc
        except MemoryError:
            raise
        except Exception as exc:
            msg = f"the {self.estimator_name} estimator cannot use this support set: {exc}"
            raise ApiProblem(422, msg, [("manifest.views", msg)],
                             slug="unusable-support-set", title="Unusable support set") from exc
        ms = (time.perf_counter() - t0) * 1000.0
        if prepared_data is not None and est.prepared is not prepared_data:
            trigger = "stale"
        self.metrics.builds.observe(ms / 1000.0, trigger)
        return Prepared(est, ms)

    @staticmethod
    def support_data(support: SupportSet, sizes: list[tuple[int, int]]) -> dict:
        cams = camera_centers([v.pose for v in support.views], support.frame)
        return {
            "frame": {"center": support.frame.center.tolist(),
                      "diameter": support.frame.diameter, "up": support.frame.up.tolist()},
            "fps_order": farthest_point_sampling(cams, len(cams)).tolist(),
            "image_sizes": [list(s) for s in sizes],
        }

    def prepared_for(self, record: ObjectRecord) -> tuple[Prepared, ObjectRecord]:
        """The cached estimator of this object version, built from the store on a miss, and
        the record it was built for: the store's current version when the object was
        replaced after `record` was read (raises ObjectNotFound when it was deleted)."""
        moved: list[ObjectRecord] = []

        def build() -> Prepared:
            stored = self.store.load(record.id)
            if stored.record.version != record.version:
                moved.append(stored.record)
                raise _VersionMoved
            if stored.record.status != "ready":  # replaced by an upload still building
                raise not_ready(stored.record)
            manifest = Manifest.model_validate(stored.manifest)
            support, _ = self.decode_support(manifest, stored.images)
            data = self.kept_prepared(record)
            prepared = self.prepare(support, "disk" if data is not None else "lazy", data)
            # kept when new, or when the estimator rebuilt the kept one (made for other
            # settings, e.g. other `rotations_deg`)
            if data is None or prepared.estimator.prepared is not data:
                self.keep_prepared(record, prepared)
            return prepared

        try:
            prepared, _built = self.cache.get_or_build((record.id, record.version), build)
        except _VersionMoved:
            return self.prepared_for(moved[0])
        return prepared, record

    def model_versions(self) -> tuple[dict[str, str | None] | None, str | None]:
        path = model_dir() / "manifest.json"
        if not path.is_file():
            return None, None
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            log.warning("unreadable model manifest %s: %s", path, exc)
            return None, None
        if not isinstance(doc, dict):
            return None, None
        models = next((doc[k] for k in ("files", "models", "stages") if k in doc), None)
        out: dict[str, str | None] = {}
        if isinstance(models, dict):
            for k, v in models.items():
                out[str(k)] = _version_of(v)
        elif isinstance(models, list):
            for i, v in enumerate(models):
                name = v.get("name", f"model{i}") if isinstance(v, dict) else f"model{i}"
                out[str(name)] = _version_of(v)
        xfeat = model_dir() / "xfeat.json"  # the real-photo feature graph's own record
        if xfeat.is_file():
            try:
                out["xfeat"] = _version_of(json.loads(xfeat.read_text()))
            except (OSError, ValueError) as exc:
                log.warning("unreadable %s: %s", xfeat, exc)
        top = doc.get("model_version", doc.get("version"))
        return out, None if top is None else str(top)


def _version_of(v) -> str | None:
    if isinstance(v, dict):
        for key in ("version", "sha256", "checksum"):
            if v.get(key) is not None:
                return str(v[key])
        return None
    return None if v is None else str(v)
