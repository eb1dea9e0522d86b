"""docker/compose.scale.yaml without a Docker engine: its shape (PostgreSQL, two replicas on
it, nginx in front of exactly those replicas), and the replicas' command run here on a
PostgreSQL store."""

from __future__ import annotations

import re
import subprocess
import sys
import time

import httpx
import yaml

from .conftest import REPO, clean_env, free_port
from .test_docker_commands import exec_form, one

COMPOSE = REPO / "docker" / "compose.scale.yaml"
NGINX = REPO / "docker" / "nginx.conf"


def services() -> dict:
    return yaml.safe_load(COMPOSE.read_text())["services"]


def replicas() -> dict:
    return {k: v for k, v in services().items() if k.startswith("cas6d-")}


def test_compose_shape():
    svc = services()
    assert svc["postgres"]["image"].startswith("postgres:15")
    assert "pg_isready" in svc["postgres"]["healthcheck"]["test"]
    reps = replicas()
    assert len(reps) == 2
    image_cmd = exec_form(one("CMD"))
    i = image_cmd.index("--store")
    for name, r in reps.items():
        env = r["environment"]
        assert re.match(r"^postgresql://[^@]+@postgres:5432/\w+$", env["CAS6D_STORE"]), name
        assert r["depends_on"]["postgres"]["condition"] == "service_healthy"
        # the image's command without --store, so CAS6D_STORE is the store
        assert r["command"] == image_cmd[:i] + image_cmd[i + 2:], name
        assert r["build"]["dockerfile"] == "docker/Dockerfile"
    lb = svc["lb"]
    assert lb["ports"] == ["8000:8000"] and set(lb["depends_on"]) == set(reps)
    assert "./nginx.conf:/etc/nginx/nginx.conf:ro" in lb["volumes"]
    upstream = re.search(r"upstream cas6d \{(.*?)\}", NGINX.read_text(), re.S).group(1)
    assert re.findall(r"server (\S+?):8000", upstream) == sorted(reps)
    assert "proxy_next_upstream error http_503 non_idempotent;" in NGINX.read_text()


def test_replica_command_serves_on_postgresql(tmp_path, pg_url):
    """The replicas' command, with their environment (the database URL swapped for the
    test server's, loopback instead of 0.0.0.0), starts ready on PostgreSQL."""
    name, r = next(iter(replicas().items()))
    cmd = list(r["command"])
    port = free_port()
    cmd[cmd.index("--host") + 1] = "127.0.0.1"
    cmd[cmd.index("--port") + 1] = str(port)
    env = clean_env(**dict(r["environment"], CAS6D_STORE=pg_url))
    log = tmp_path / "replica.log"
    with open(log, "wb") as f:
        proc = subprocess.Popen([sys.executable, *cmd[1:]], env=env, cwd=tmp_path, stdout=f,
                                stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, log.read_text()[-3000:]
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.2)
        assert httpx.get(f"http://127.0.0.1:{port}/objects", timeout=10).json()["total"] == 0
    finally:
        proc.terminate()
        proc.wait(15)
    assert not (tmp_path / "cas6d-store").exists()  # nothing written beside: the database
