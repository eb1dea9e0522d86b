"""Prometheus text exposition (format 0.0.4), written by hand: no extra dependency.

Metrics are per process; with several uvicorn workers each scrape sees one worker.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
MAX_STAGE_LABELS = 64


def _esc(v: str) -> str:
    return str(v).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _labels(names: tuple[str, ...], values: tuple[str, ...], extra: str = "") -> str:
    parts = [f'{n}="{_esc(v)}"' for n, v in zip(names, values, strict=True)]
    if extra:
        parts.append(extra)
    return "{" + ",".join(parts) + "}" if parts else ""


def _num(v: float) -> str:
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    return repr(float(v)) if not float(v).is_integer() else str(int(v))


class Counter:
    def __init__(self, name: str, help_: str, labels: tuple[str, ...] = ()) -> None:
        self.name, self.help, self.label_names = name, help_, labels
        self._values: dict[tuple[str, ...], float] = {}
        self._lock = threading.Lock()

    def inc(self, *labels: str, by: float = 1.0) -> None:
        with self._lock:
            self._values[labels] = self._values.get(labels, 0.0) + by

    def render(self) -> list[str]:
        out = [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} counter"]
        with self._lock:
            items = sorted(self._values.items())
        out += [f"{self.name}{_labels(self.label_names, k)} {_num(v)}" for k, v in items]
        return out


class Histogram:
    def __init__(self, name: str, help_: str, labels: tuple[str, ...] = (),
                 buckets: tuple[float, ...] = LATENCY_BUCKETS, max_series: int = 10_000) -> None:
        self.name, self.help, self.label_names = name, help_, labels
        self.buckets = tuple(sorted(buckets)) + (math.inf,)
        self.max_series = max_series
        self._series: dict[tuple[str, ...], list] = {}  # labels -> [bucket counts, sum, count]
        self._lock = threading.Lock()

    def observe(self, value: float, *labels: str) -> None:
        if not math.isfinite(value):
            return
        with self._lock:
            s = self._series.get(labels)
            if s is None:
                if len(self._series) >= self.max_series:
                    return
                s = self._series[labels] = [[0] * len(self.buckets), 0.0, 0]
            for i, b in enumerate(self.buckets):
                if value <= b:
                    s[0][i] += 1
            s[1] += value
            s[2] += 1

    def render(self) -> list[str]:
        out = [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} histogram"]
        with self._lock:
            items = sorted((k, ([*v[0]], v[1], v[2])) for k, v in self._series.items())
        for k, (counts, total, n) in items:
            for b, c in zip(self.buckets, counts, strict=True):
                le = 'le="' + _num(b) + '"'
                out.append(f"{self.name}_bucket{_labels(self.label_names, k, le)} {c}")
            out.append(f"{self.name}_sum{_labels(self.label_names, k)} {_num(total)}")
            out.append(f"{self.name}_count{_labels(self.label_names, k)} {n}")
        return out


class Gauge:
    """Read at scrape time from a callback (`kind="counter"` for monotonic totals)."""

    def __init__(self, name: str, help_: str, fn: Callable[[], float],
                 kind: str = "gauge") -> None:
        self.name, self.help, self.fn, self.kind = name, help_, fn, kind

    def render(self) -> list[str]:
        try:
            v = float(self.fn())
        except Exception:  # a failing probe must not break the scrape
            v = math.nan
        val = "NaN" if math.isnan(v) else _num(v)
        return [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} {self.kind}",
                f"{self.name} {val}"]


class Metrics:
    def __init__(self) -> None:
        self.started = time.time()
        self.requests = Counter("cas6d_http_requests_total", "HTTP requests by route and status",
                                ("method", "route", "status"))
        self.latency = Histogram("cas6d_http_request_duration_seconds",
                                 "HTTP request latency by route", ("method", "route"))
        self.stages = Histogram("cas6d_pose_stage_duration_seconds",
                                "pose request stage durations (from timing_ms)", ("stage",),
                                max_series=MAX_STAGE_LABELS)
        self.builds = Histogram("cas6d_estimator_build_duration_seconds",
                                "time to prepare an estimator for an object, by trigger: upload, "
                                "lazy (first use), disk (kept preparation read) or stale (kept "
                                "preparation made for other settings, rebuilt)", ("trigger",))
        self.poses = Counter("cas6d_pose_results_total", "pose requests by outcome", ("found",))
        self.gauges: list[Gauge] = []

    def gauge(self, name: str, help_: str, fn: Callable[[], float],
              kind: str = "gauge") -> None:
        self.gauges.append(Gauge(name, help_, fn, kind))

    def observe_timing(self, timing_ms: dict[str, float]) -> None:
        for stage, ms in timing_ms.items():
            self.stages.observe(float(ms) / 1000.0, str(stage)[:64])

    def render(self) -> str:
        lines: list[str] = []
        for m in (self.requests, self.latency, self.stages, self.builds, self.poses,
                  *self.gauges):
            lines += m.render()
        return "\n".join(lines) + "\n"


class MetricsMiddleware:
    """Pure ASGI: counts requests by route template and status, times them."""

    def __init__(self, app, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = {"code": 500}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            method = scope.get("method", "")
            self.metrics.requests.inc(method, path, str(status["code"]))
            self.metrics.latency.observe(time.perf_counter() - start, method, path)
