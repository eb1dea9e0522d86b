"""Load test on loopback: throughput and latency of 1 and 2 replicas on one PostgreSQL store,
and what happens at twice the sustainable rate (503 + Retry-After, never another error).

    python -m service.loadtest --estimator nearest-view --json docs/loadtest.json

It starts a throw-away PostgreSQL server (`store.pg_server`, or uses `--store URL`), starts
replica processes (`python -m service serve`, `--threads` CPU threads and `--queue-size`
waiting slots each), uploads the LM-O ape (16 support views) through the first replica, then
runs four phases, each bounded by `--duration` seconds and `--max-requests` requests:

* closed loop on 1 replica with `threads` clients sending back to back: its sustainable
  rate (every request admitted, none waits for a thread);
* open loop on 1 replica at twice that rate;
* the same two on 2 replicas (clients spread round-robin over the replicas, as a load
  balancer would), the open loop at twice the 2-replica rate.

Every answer is counted by status; a 503 counts as correct only with a Retry-After header
and a problem+json body.  Anything else (another status, a connection error, a client
timeout of `--timeout` seconds) is a failure, and the run exits with status 1.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Replica:
    """One `python -m service serve` process on a free loopback port."""

    def __init__(self, store: str, env: dict[str, str], log_dir: Path) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        full = {k: v for k, v in os.environ.items() if not k.startswith("CAS6D_")}
        full.update(env, CAS6D_STORE=store, PYTHONUNBUFFERED="1")
        log = open(log_dir / f"replica-{self.port}.log", "wb")  # noqa: SIM115 - child owns it
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service", "serve", "--host", "127.0.0.1",
             "--port", str(self.port), "--log-level", "warning"],
            env=full, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        log.close()

    def wait_ready(self, timeout: float = 120.0) -> None:
        import httpx

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"replica exited with {self.proc.returncode}")
            try:
                if httpx.get(self.url + "/readyz", timeout=2.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"replica {self.url} not ready after {timeout}s")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@dataclass
class Query:
    object_id: str
    image: bytes
    camera: str  # the camera part (JSON)
    options: str  # the options part (JSON)


@dataclass
class Outcome:
    status: int | None  # None: no answer (connection error or client timeout)
    latency_ms: float
    error: str = ""  # why the answer counts as a failure; "" when it is correct


@dataclass
class Phase:
    name: str
    replicas: int
    mode: str  # "closed" (clients back to back) or "open" (arrivals at a fixed rate)
    offered_rps: float | None  # the open loop's arrival rate
    concurrency: int | None  # the closed loop's clients
    requests: int = 0
    duration_s: float = 0.0
    throughput_rps: float = 0.0  # answers 200 per second
    statuses: dict[str, int] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)
    latency_ms: dict[str, float | None] = field(default_factory=dict)  # of the 200s
    latency_503_ms: dict[str, float | None] = field(default_factory=dict)


def _pcts(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p95": None, "max": None}
    a = np.asarray(values)
    return {"p50": round(float(np.percentile(a, 50)), 1),
            "p95": round(float(np.percentile(a, 95)), 1), "max": round(float(a.max()), 1)}


async def _one(client, url: str, q: Query, timeout: float) -> Outcome:
    import httpx

    t0 = time.perf_counter()
    try:
        r = await client.post(f"{url}/objects/{q.object_id}/pose",
                              data={"camera": q.camera, "options": q.options},
                              files={"image": ("query.jpg", q.image, "image/jpeg")},
                              timeout=timeout)
    except httpx.TimeoutException:
        return Outcome(None, (time.perf_counter() - t0) * 1000.0, "timeout")
    except httpx.HTTPError as exc:
        return Outcome(None, (time.perf_counter() - t0) * 1000.0, type(exc).__name__)
    ms = (time.perf_counter() - t0) * 1000.0
    if r.status_code == 200:
        return Outcome(200, ms)
    if r.status_code == 503:
        ok = (r.headers.get("retry-after", "").isdigit()
              and r.headers.get("content-type", "").startswith("application/problem+json"))
        return Outcome(503, ms, "" if ok else "503 without Retry-After")
    return Outcome(r.status_code, ms, f"status {r.status_code}")


async def _warm(url: str, q: Query, timeout: float) -> None:
    import httpx

    async with httpx.AsyncClient() as client:
        o = await _one(client, url, q, timeout)
    if o.status != 200 or o.error:
        raise RuntimeError(f"the first query on {url} failed: {o}")


def _summarise(phase: Phase, outcomes: list[Outcome], elapsed: float) -> Phase:
    phase.requests = len(outcomes)
    phase.duration_s = round(elapsed, 2)
    for o in outcomes:
        key = str(o.status) if o.status is not None else "none"
        phase.statuses[key] = phase.statuses.get(key, 0) + 1
        if o.error:
            phase.failures[o.error] = phase.failures.get(o.error, 0) + 1
    ok = [o.latency_ms for o in outcomes if o.status == 200 and not o.error]
    phase.throughput_rps = round(len(ok) / elapsed, 2) if elapsed > 0 else 0.0
    phase.latency_ms = _pcts(ok)
    phase.latency_503_ms = _pcts([o.latency_ms for o in outcomes if o.status == 503])
    return phase


async def closed_loop(urls: list[str], q: Query, clients: int, duration: float,
                      max_requests: int, timeout: float) -> tuple[list[Outcome], float]:
    """`clients` clients, client i on replica i mod len(urls), each sending back to back."""
    import httpx

    outcomes: list[Outcome] = []
    t0 = time.monotonic()
    limits = httpx.Limits(max_connections=clients + 4)
    async with httpx.AsyncClient(limits=limits) as client:
        async def worker(i: int) -> None:
            while time.monotonic() - t0 < duration and len(outcomes) < max_requests:
                outcomes.append(await _one(client, urls[i % len(urls)], q, timeout))

        await asyncio.gather(*(worker(i) for i in range(clients)))
    return outcomes, time.monotonic() - t0


async def open_loop(urls: list[str], q: Query, rate: float, duration: float,
                    max_requests: int, timeout: float) -> tuple[list[Outcome], float]:
    """Requests arriving every 1/rate s (round-robin over the replicas), whatever the
    answers; waits for the last answer (each bounded by `timeout`)."""
    import httpx

    n = max(1, min(max_requests, int(rate * duration)))
    t0 = time.monotonic()
    limits = httpx.Limits(max_connections=None, max_keepalive_connections=64)
    async with httpx.AsyncClient(limits=limits) as client:
        tasks = []
        for i in range(n):
            delay = t0 + i / rate - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            tasks.append(asyncio.create_task(_one(client, urls[i % len(urls)], q, timeout)))
        outcomes = list(await asyncio.gather(*tasks))
    return outcomes, time.monotonic() - t0


def _lmo_query(data: Path, shots: int) -> tuple[dict, dict[str, bytes], Query]:
    """The LM-O ape's support set (scene 2, FPS views) and its first well-visible query."""
    from .datasets import bop

    obj = bop.load_object(data, 1)
    anns = bop.load_scene_annotations(data, 2, 1)
    support, queries = bop.split_support_queries(anns, shots, obj.box_center)
    manifest = bop.support_manifest(obj, support, "lmo-ape").model_dump(mode="json",
                                                                         exclude_none=True)
    images = {a.name: a.image_path.read_bytes() for a in support}
    a = next(a for a in queries if a.visib_fract >= 0.9)
    return manifest, images, Query("lmo-ape", a.image_path.read_bytes(),
                                   json.dumps({"K": np.asarray(a.K).tolist()}), "{}")


def _upload(url: str, manifest: dict, images: dict[str, bytes]) -> None:
    import httpx

    files = [("images", (n, b, "image/jpeg")) for n, b in images.items()]
    r = httpx.put(f"{url}/objects/{manifest['id']}", data={"manifest": json.dumps(manifest)},
                  files=files, timeout=600.0)
    if r.status_code not in (200, 201):
        raise RuntimeError(f"upload failed: {r.status_code} {r.text[:500]}")


def run(args: argparse.Namespace) -> dict:
    from .store.pg_server import LocalPostgres

    load_before = [round(x, 2) for x in os.getloadavg()]
    work = Path(tempfile.mkdtemp(prefix="cas6d-load-"))
    pg = None
    store = args.store
    if store is None:
        pg = LocalPostgres(durable=True).start()
        store = pg.url
    env = {"CAS6D_ESTIMATOR": args.estimator, "CAS6D_THREADS": str(args.threads),
           "CAS6D_QUEUE_SIZE": str(args.queue_size), "CAS6D_RETRY_AFTER_S": "1"}
    if args.estimator_modules:
        env["CAS6D_ESTIMATOR_MODULES"] = args.estimator_modules
    manifest, images, q = _lmo_query(Path(args.data), args.shots)
    q.options = args.query_options
    replicas: list[Replica] = []
    phases: list[Phase] = []
    finished = False
    try:
        replicas += [Replica(store, env, work) for _ in range(2)]  # started together
        for r in replicas:
            r.wait_ready()
        _upload(replicas[0].url, manifest, images)
        for n in (1, 2):  # the second replica idles during the 1-replica phases
            urls = [r.url for r in replicas[:n]]
            for u in urls:  # each replica prepares the object once (from the store)
                asyncio.run(_warm(u, q, args.timeout))
            clients = n * args.threads
            out, t = asyncio.run(closed_loop(urls, q, clients, args.duration,
                                             args.max_requests, args.timeout))
            closed = _summarise(Phase(f"{n} replica{'s' * (n > 1)}, sustainable", n, "closed",
                                      None, clients), out, t)
            phases.append(closed)
            rate = 2 * max(closed.throughput_rps, 0.1)
            out, t = asyncio.run(open_loop(urls, q, rate, args.duration, args.max_requests,
                                           args.timeout))
            phases.append(_summarise(Phase(f"{n} replica{'s' * (n > 1)}, 2x sustainable", n,
                                           "open", round(rate, 2), None), out, t))
            print(json.dumps(asdict(phases[-2])), json.dumps(asdict(phases[-1])), sep="\n",
                  flush=True)
        finished = True
    finally:
        for r in replicas:
            r.stop()
        if pg is not None:
            pg.stop()
        if finished:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"the replicas' logs are in {work}", file=sys.stderr)
    failures = sum(sum(p.failures.values()) for p in phases)
    return {
        "command": "python -m service.loadtest " + " ".join(sys.argv[1:]),
        "estimator": args.estimator, "query_options": json.loads(args.query_options),
        "threads_per_replica": args.threads, "queue_size": args.queue_size,
        "duration_s": args.duration, "max_requests": args.max_requests,
        "timeout_s": args.timeout,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version(),
                    "load_average_1_5_15_min": {"before": load_before,
                                                "after": [round(x, 2) for x in os.getloadavg()]},
                    "nice": os.nice(0)},
        "store": "postgresql (local, loopback)" if pg is not None else "postgresql (--store)",
        "phases": [asdict(p) for p in phases],
        "overload_answers_503": all(p.statuses.get("503", 0) > 0 for p in phases
                                    if p.mode == "open"),
        "failures": failures,
    }


def table(doc: dict) -> str:
    """The phases as a Markdown table."""
    rows = ["| phase | offered | answered 200/s | 503 | p50 / p95 ms (200) | p95 ms (503) |"
            " failures |", "|---|---|---|---|---|---|---|"]
    for p in doc["phases"]:
        n = p["concurrency"]
        offered = (f"{n} client{'s' * (n != 1)}" if p["mode"] == "closed"
                   else f"{p['offered_rps']} req/s")
        lat, l503 = p["latency_ms"], p["latency_503_ms"]
        rows.append(f"| {p['name']} | {offered} | {p['throughput_rps']} |"
                    f" {p['statuses'].get('503', 0)} / {p['requests']} |"
                    f" {lat['p50']} / {lat['p95']} | {l503['p95'] if l503['p95'] else '-'} |"
                    f" {sum(p['failures'].values())} |")
    return "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.loadtest", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--estimator", default="nearest-view", help="CAS6D_ESTIMATOR of the replicas")
    p.add_argument("--estimator-modules", default="", help="CAS6D_ESTIMATOR_MODULES")
    p.add_argument("--query-options", default="{}", help="the queries' options part (JSON)")
    p.add_argument("--data", default=str(REPO.parent / "shared" / "data" / "lmo"),
                   help="the LM-O dataset (BOP layout)")
    p.add_argument("--shots", type=int, default=16, help="support views of the ape")
    p.add_argument("--store", default=None,
                   help="a PostgreSQL URL (default: a throw-away local server)")
    p.add_argument("--threads", type=int, default=1, help="CAS6D_THREADS per replica")
    p.add_argument("--queue-size", type=int, default=2, help="CAS6D_QUEUE_SIZE per replica")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per phase")
    p.add_argument("--max-requests", type=int, default=400, help="requests per phase at most")
    p.add_argument("--timeout", type=float, default=60.0, help="client timeout per request (s)")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--table", action="store_true", help="print the Markdown table")
    args = p.parse_args(argv)
    json.loads(args.query_options)
    doc = run(args)
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    print(table(doc), end="")
    ok = doc["failures"] == 0 and doc["overload_answers_503"]
    print("OK: overload answered 503 + Retry-After, no other failure" if ok
          else f"FAILED: {doc['failures']} failure(s), 503 under overload: "
               f"{doc['overload_answers_503']}", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
