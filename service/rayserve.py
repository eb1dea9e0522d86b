"""Ray Serve deployment of the HTTP app (the `scale` extra), multiplexed by object id.

    python -m service.rayserve --replicas 2 --port 8000           # a local Ray cluster
    python -m service.rayserve --address auto --autoscale 1:8 --host 0.0.0.0   # a running one

Each replica runs the same FastAPI app (`api.app.create_app`, settings from `CAS6D_*`) as the
Ray Serve ingress, so the HTTP contract is unchanged.  A pose query passes through Ray
Serve's model multiplexing keyed by the object id: the replica registers the object as one
it holds prepared (at most `--objects-per-replica`; the least recently used one is dropped
from its cache when another arrives), and Ray's proxy sends a request that carries the
header ``serve_multiplexed_model_id: <object id>`` to a replica that holds that object.  The
replicas share the store, so it must be a PostgreSQL URL when they run on several hosts.

Every reply carries ``X-Cas6D-Replica`` (the Ray replica id and process id), and each
replica's ``/metrics`` counts the pose requests it took for objects it already held
(``cas6d_multiplexed_held_total``) and those that made it take one on
(``cas6d_multiplexed_loads_total``), beside its prepared-object cache hits.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from typing import Any

APP_NAME = "cas6d"


class _Held:
    """An object held by a replica (Ray's multiplexed "model"): dropping it from Ray's LRU
    drops the object's prepared estimators from the replica's cache."""

    def __init__(self, svc: Any, object_id: str) -> None:
        self.svc, self.object_id = svc, object_id

    def __del__(self) -> None:
        cache = getattr(self.svc, "cache", None)
        if cache is not None:
            cache.evict(self.object_id)


def _replica_header(app, value: str):
    """`app` with the header X-Cas6D-Replica added to every HTTP reply."""

    async def wrapped(scope, receive, send):
        if scope["type"] != "http":
            return await app(scope, receive, send)

        async def send_with_header(message):
            if message["type"] == "http.response.start":
                message = dict(message, headers=[*message.get("headers", []),
                                                 (b"x-cas6d-replica", value.encode())])
            await send(message)

        return await app(scope, receive, send_with_header)

    return wrapped


def build_app(*, replicas: int | None = 2, autoscale: tuple[int, int] | None = None,
              target_ongoing: float = 2.0, objects_per_replica: int = 8,
              num_cpus: float = 1.0, max_ongoing: int = 16, max_queued: int = 64,
              env: dict[str, str] | None = None):
    """The Ray Serve application: `replicas` fixed replicas, or `autoscale` = (min, max)
    with `target_ongoing` requests per replica; `max_ongoing` requests admitted by a replica
    at once (its own work queue answers 503 with Retry-After beyond `CAS6D_THREADS +
    CAS6D_QUEUE_SIZE`, so `max_ongoing` above that keeps this answer) and `max_queued`
    waiting in Ray's router (beyond: Ray's own plain 503, without Retry-After); `env` is set
    in each replica before the app reads its settings."""
    from ray import serve

    env = dict(env if env is not None else {k: v for k, v in os.environ.items()
                                            if k.startswith("CAS6D_")})

    @serve.ingress()
    class Cas6D:
        def __init__(self, env: dict[str, str]) -> None:
            os.environ.update(env)
            self.loads = 0
            self.held_hits = 0

        def __serve_build_asgi_app__(self):
            from .api.app import create_app

            app = create_app()
            svc = self.svc = app.state.svc
            svc.before_pose = self.before_pose
            m = svc.metrics
            m.gauge("cas6d_multiplexed_loads_total", "pose requests that made this replica "
                    "take on their object (Ray Serve multiplexing)", lambda: self.loads,
                    "counter")
            m.gauge("cas6d_multiplexed_held_total", "pose requests for an object this replica "
                    "already held", lambda: self.held_hits, "counter")
            ctx = serve.get_replica_context()
            return _replica_header(app, f"{ctx.replica_id.unique_id}:{os.getpid()}")

        async def before_pose(self, object_id: str) -> None:
            loads = self.loads
            await self.hold(object_id)
            if self.loads == loads:
                self.held_hits += 1

        @serve.multiplexed(max_num_models_per_replica=objects_per_replica)
        async def hold(self, object_id: str) -> _Held:
            self.loads += 1
            return _Held(self.svc, object_id)

    options: dict[str, Any] = {
        "ray_actor_options": {"num_cpus": num_cpus},
        "max_ongoing_requests": max_ongoing, "max_queued_requests": max_queued,
        "health_check_period_s": 2, "graceful_shutdown_timeout_s": 5,
    }
    if autoscale is not None:
        options["autoscaling_config"] = {
            "min_replicas": autoscale[0], "max_replicas": autoscale[1],
            "target_ongoing_requests": target_ongoing}
    else:
        options["num_replicas"] = replicas
    return serve.deployment(Cas6D, name="Cas6D", **options).bind(env)


def _autoscale(text: str) -> tuple[int, int]:
    lo, _, hi = text.partition(":")
    try:
        pair = int(lo), int(hi)
    except ValueError as exc:
        raise argparse.ArgumentTypeError("--autoscale takes MIN:MAX, e.g. 1:8") from exc
    if not 0 <= pair[0] <= pair[1] or pair[1] < 1:
        raise argparse.ArgumentTypeError("--autoscale needs 0 <= MIN <= MAX and MAX >= 1")
    return pair


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.rayserve", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--address", default=None,
                   help="Ray cluster to join ('auto': the one `ray start` runs here); "
                        "default: start a local one")
    p.add_argument("--num-cpus", type=int, default=None,
                   help="CPUs of the local cluster (default: all)")
    p.add_argument("--host", default="127.0.0.1", help="HTTP proxy bind address")
    p.add_argument("--port", type=int, default=8000, help="HTTP proxy port")
    p.add_argument("--replicas", type=int, default=2, help="fixed number of replicas")
    p.add_argument("--autoscale", type=_autoscale, default=None, metavar="MIN:MAX",
                   help="autoscale between MIN and MAX replicas instead of --replicas")
    p.add_argument("--target-ongoing", type=float, default=2.0,
                   help="autoscaling: ongoing requests per replica to aim at")
    p.add_argument("--objects-per-replica", type=int, default=8,
                   help="objects a replica holds prepared (multiplexing LRU)")
    p.add_argument("--replica-cpus", type=float, default=1.0, help="CPUs reserved per replica")
    p.add_argument("--max-ongoing", type=int, default=None,
                   help="requests a replica takes at once (default: CAS6D_THREADS + "
                        "CAS6D_QUEUE_SIZE + 2, so that the replica's own 503 with Retry-After "
                        "answers an overload before Ray's plain 503)")
    p.add_argument("--max-queued", type=int, default=64,
                   help="requests waiting in Ray's router; beyond: 503")
    args = p.parse_args(argv)
    if args.replicas < 1:
        p.error("--replicas must be >= 1")
    from .settings import Settings

    settings = Settings()
    max_ongoing = args.max_ongoing or settings.threads + settings.queue_size + 2
    try:
        import ray
        from ray import serve
    except ImportError:
        print("Ray Serve is not installed: pip install 'cas6d-service[scale]'", file=sys.stderr)
        return 2
    ray.init(address=args.address, num_cpus=args.num_cpus if args.address is None else None,
             include_dashboard=False, log_to_driver=False)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        serve.start(http_options={"host": args.host, "port": args.port})
        serve.run(build_app(replicas=args.replicas, autoscale=args.autoscale,
                            target_ongoing=args.target_ongoing,
                            objects_per_replica=args.objects_per_replica,
                            num_cpus=args.replica_cpus, max_ongoing=max_ongoing,
                            max_queued=args.max_queued),
                  name=APP_NAME, route_prefix="/", blocking=False)
        print(f"cas6d on Ray Serve at http://{args.host}:{args.port}", flush=True)
        stop.wait()
    finally:
        serve.shutdown()
        ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
