"""Fixtures for the HTTP contract tests: real uvicorn processes on loopback, LM-O data."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"
LMO = SHARED / "data" / "lmo"
SCENE, OBJ_ID, SHOTS = 2, 1, 16
API_KEY = "test-key"
FAKE_MODULE = "tests.api.fake_estimators"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAS6D_")}
    env["PYTHONUNBUFFERED"] = "1"
    env.update({k: str(v) for k, v in extra.items()})
    return env


class Server:
    """`python -m service serve` in a subprocess; restartable on the same store."""

    def __init__(self, store: Path, log_dir: Path, env: dict[str, str] | None = None,
                 args: tuple[str, ...] = ()) -> None:
        self.store = store
        self.log_dir = log_dir
        self.env = clean_env(**(env or {}))
        self.args = args
        self.proc: subprocess.Popen | None = None
        self.port = 0
        self.starts = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 60.0, wait_for: str = "/readyz") -> Server:
        """Start the server and wait until `wait_for` answers 200."""
        self.port = free_port()
        self.starts += 1
        log = open(self.log_dir / f"server-{self.port}-{self.starts}.log", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service", "serve", "--host", "127.0.0.1",
             "--port", str(self.port), "--store", str(self.store), "--log-level", "warning",
             *self.args], cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        log.close()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: {self.log()}")
            try:
                r = httpx.get(self.url + wait_for, timeout=2.0)
                if r.status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"server not ready after {timeout}s: {self.log()}")

    def stop(self, kill: bool = False) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL if kill else signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.proc = None

    def restart(self) -> Server:
        self.stop()
        return self.start()

    def log(self) -> str:
        logs = sorted(self.log_dir.glob("server-*.log"), key=lambda p: p.stat().st_mtime)
        return logs[-1].read_text(errors="replace")[-4000:] if logs else ""

    def client(self, **kw) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=120.0, **kw)


# ----------------------------------------------------------------------------------- data
@dataclass
class LmoObject:
    object_id: str
    manifest: dict  # Manifest JSON
    images: dict[str, bytes]  # support images by views[].image
    support: list  # BopAnnotation
    queries: list  # BopAnnotation, well visible (visib_fract >= 0.9), spread over the sequence
    diameter: float

    def upload_parts(self, names: list[str] | None = None):
        names = names if names is not None else list(self.images)
        return ({"manifest": json.dumps(self.manifest)},
                [("images", (n, self.images[n], "image/jpeg")) for n in names])


@pytest.fixture(scope="session")
def lmo_ape() -> LmoObject:
    if not (LMO / "test" / f"{SCENE:06d}" / "scene_gt.json").is_file():
        pytest.skip(f"LM-O data not found under {LMO}")
    from service.datasets import bop

    obj = bop.load_object(LMO, OBJ_ID)
    anns = bop.load_scene_annotations(LMO, SCENE, OBJ_ID)
    support, queries = bop.split_support_queries(anns, SHOTS, obj.box_center)
    manifest = bop.support_manifest(obj, support, "lmo-ape")
    images = {a.name: a.image_path.read_bytes() for a in support}
    visible = [a for a in queries if a.visib_fract >= 0.9]
    step = max(1, len(visible) // 6)
    return LmoObject("lmo-ape", manifest.model_dump(mode="json", exclude_none=True), images,
                     support, visible[::step][:6], float(obj.diameter))


# ----------------------------------------------------------------------------------- postgres
@pytest.fixture(scope="session")
def postgres():
    """One PostgreSQL server for the session: initdb + pg_ctl in a temporary directory,
    127.0.0.1 only; stopped and deleted at the end."""
    from service.store.pg_server import LocalPostgres, find_pg_bin

    if find_pg_bin() is None:
        pytest.skip("PostgreSQL binaries (initdb, pg_ctl) not found: install postgresql "
                    "(Debian: /usr/lib/postgresql/<major>/bin) or set CAS6D_PG_BIN")
    pg = LocalPostgres().start()
    yield pg
    pg.stop()


_DATABASES = iter(range(1, 10**6))


@pytest.fixture
def pg_url(postgres) -> str:
    """A new empty database on the session's server (its URL)."""
    return postgres.create_database(f"cas6d_test_{next(_DATABASES)}")


def store_location(kind: str, d: Path, request) -> str:
    """A directory store under `d`, or a new database on the session's PostgreSQL server."""
    if kind == "directory":
        return str(d / "store")
    pg = request.getfixturevalue("postgres")
    return pg.create_database(f"cas6d_{d.name.replace('-', '_').lower()}")


# ----------------------------------------------------------------------------------- servers
STORES = ["directory", "postgresql"]


@pytest.fixture(scope="session", params=STORES)
def real_server(request, tmp_path_factory):
    """Default settings except the store.  On the directory store it runs the default
    estimator (the real contract); on PostgreSQL the test-oracle estimator, so that the
    contract's upload, list, restart and delete paths run against the database in seconds."""
    d = tmp_path_factory.mktemp(f"real-{request.param}")
    env = {}
    if request.param == "postgresql":
        from . import fake_estimators  # noqa: F401 - registers test-oracle in this process too

        env = {"CAS6D_ESTIMATOR": "test-oracle", "CAS6D_ESTIMATOR_MODULES": FAKE_MODULE}
    server = Server(store_location(request.param, d, request), d, env=env).start()
    yield server
    server.stop()


@pytest.fixture(scope="session", params=STORES)
def fake_server(request, tmp_path_factory):
    """The test-only oracle estimator, an API key, small limits and a tiny work queue."""
    d = tmp_path_factory.mktemp(f"fake-{request.param}")
    (d / "models").mkdir()
    (d / "models" / "manifest.json").write_text(json.dumps({
        "format": "cas6d-onnx", "model_version": "test-1",
        "files": {"detector": {"path": "detector.onnx", "sha256": "abc123"}}}))
    server = Server(store_location(request.param, d, request), d, env={
        "CAS6D_MODEL_DIR": str(d / "models"),
        "CAS6D_ESTIMATOR": "test-oracle", "CAS6D_ESTIMATOR_MODULES": FAKE_MODULE,
        "CAS6D_API_KEY": API_KEY, "CAS6D_THREADS": "1", "CAS6D_QUEUE_SIZE": "1",
        "CAS6D_MAX_BODY_BYTES": str(4 * 1024 * 1024), "CAS6D_MAX_VIEWS": "20",
        "CAS6D_MAX_IMAGE_PIXELS": str(1024 * 1024)}).start()
    yield server
    server.stop()


@pytest.fixture
def fake(fake_server):
    with fake_server.client(headers={"X-API-Key": API_KEY}) as c:
        yield c


@pytest.fixture
def real(real_server):
    with real_server.client() as c:
        yield c


@pytest.fixture(scope="session")
def ape_on_fake(fake_server, lmo_ape):
    """lmo-ape uploaded once to the fake server."""
    data, files = lmo_ape.upload_parts()
    with fake_server.client(headers={"X-API-Key": API_KEY}) as c:
        r = c.put(f"/objects/{lmo_ape.object_id}", data=data, files=files)
        assert r.status_code in (200, 201), r.text
    return lmo_ape
