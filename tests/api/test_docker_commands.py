"""docker/Dockerfile without a Docker engine: run its install and start commands here.

* The CMD (and the HEALTHCHECK command) always run, against the package importable from this
  interpreter, on a temporary store and a free loopback port.
* The full install (COPY + `RUN pip install` in a fresh venv, then the CMD from that venv)
  needs PyPI: it runs only with CAS6D_TEST_PIP=1 (CI sets it; it takes a few minutes).
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
import venv
from pathlib import Path

import httpx
import pytest

from .conftest import REPO, clean_env, free_port

DOCKERFILE = REPO / "docker" / "Dockerfile"


def instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with line continuations joined and comments dropped."""
    out, buf = [], ""
    for line in DOCKERFILE.read_text().splitlines():
        s = line.strip()
        if not buf and (not s or s.startswith("#")):
            continue
        if s.endswith("\\"):
            buf += s[:-1] + " "
            continue
        buf += s
        word, _, rest = buf.partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def one(name: str) -> str:
    found = [a for i, a in instructions() if i == name]
    assert len(found) == 1, (name, found)
    return found[0]


def exec_form(args: str) -> list[str]:
    value = json.loads(args)
    assert isinstance(value, list) and all(isinstance(x, str) for x in value)
    return value


def env_lines() -> dict[str, str]:
    env = {}
    for ins, args in instructions():
        if ins == "ENV":
            for tok in shlex.split(args):
                k, _, v = tok.partition("=")
                env[k] = v
    return env


def with_flag(cmd: list[str], flag: str, value: str) -> list[str]:
    cmd = list(cmd)
    cmd[cmd.index(flag) + 1] = value
    return cmd


def start_cmd(python: str, store: Path, log: Path) -> tuple[subprocess.Popen, int]:
    cmd = exec_form(one("CMD"))
    assert cmd[:4] == ["python", "-m", "service", "serve"]
    port = free_port()
    cmd = [python, *cmd[1:]]
    cmd = with_flag(with_flag(with_flag(cmd, "--port", str(port)), "--store", str(store)),
                    "--host", "127.0.0.1")  # loopback only in tests
    env = clean_env(**{k: v for k, v in env_lines().items() if k.startswith("CAS6D_")})
    env.update(CAS6D_PORT=str(port), CAS6D_STORE=str(store), CAS6D_HOST="127.0.0.1")
    with open(log, "wb") as f:
        proc = subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, cwd=store.parent)
    return proc, port


def wait_healthy(proc: subprocess.Popen, port: int, log: Path, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, log.read_text()[-3000:]
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise AssertionError("no /healthz: " + log.read_text()[-3000:])


def healthcheck(python: str, port: int) -> int:
    args = one("HEALTHCHECK")
    assert "CMD" in args
    cmd = exec_form(args.split("CMD", 1)[1].strip())
    assert cmd[0] == "python"
    return subprocess.run([python, *cmd[1:]], env=clean_env(CAS6D_PORT=str(port)),
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                          timeout=30).returncode


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()


def test_dockerfile_shape():
    assert one("FROM") == "python:3.11-slim"
    user = one("USER")
    assert user not in ("root", "0")
    assert "/data" in one("VOLUME")
    assert "/healthz" in one("HEALTHCHECK")
    assert "torch" not in DOCKERFILE.read_text().replace("no torch", "")
    runs = [a for i, a in instructions() if i == "RUN" and "pip install" in a]
    assert len(runs) == 1
    assert env_lines()["CAS6D_STORE"] == "/data"


def test_cmd_and_healthcheck_run(tmp_path):
    """The image's start command serves /healthz; the HEALTHCHECK command succeeds on it."""
    store = tmp_path / "data"
    log = tmp_path / "server.log"
    proc, port = start_cmd(sys.executable, store, log)
    try:
        wait_healthy(proc, port, log)
        assert healthcheck(sys.executable, port) == 0
        assert httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=10).status_code == 200
    finally:
        stop(proc)
    assert healthcheck(sys.executable, port) != 0  # and fails once the server is gone


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("CAS6D_TEST_PIP", "1" if os.environ.get("CI") else "0") != "1",
                    reason="needs PyPI access: runs in CI (CI=true) or with CAS6D_TEST_PIP=1; "
                           "it pip-installs the Dockerfile's runtime into a fresh venv")
def test_install_in_fresh_venv(tmp_path):
    ctx = tmp_path / "app"
    ctx.mkdir()
    for ins, args in instructions():  # emulate COPY (sources relative to the repo root)
        if ins != "COPY":
            continue
        *srcs, dest = shlex.split(args)
        into_dir = dest.endswith("/") or dest in (".", "./") or len(srcs) > 1
        for src in srcs:
            s = REPO / src
            assert s.exists(), f"COPY source {src} is missing from the repository"
            target = ctx / dest / s.name if into_dir else ctx / dest
            target.parent.mkdir(parents=True, exist_ok=True)
            if s.is_dir():
                shutil.copytree(s, target, ignore=shutil.ignore_patterns("__pycache__"))
            else:
                shutil.copy2(s, target)
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = str(env_dir / "bin" / "python")
    run = next(a for i, a in instructions() if i == "RUN" and "pip install" in a)
    for part in run.split("&&"):
        argv = shlex.split(part)
        argv = [py, "-m", "pip", *argv[1:]] if argv[:2] == ["pip", "install"] else (
            [py, *argv[1:]] if argv[0] == "python" else argv)
        subprocess.run(argv, cwd=ctx, check=True, timeout=1200, env=clean_env())
    no_torch = subprocess.run([py, "-c", "import importlib.util, sys; "
                               "sys.exit(importlib.util.find_spec('torch') is not None)"])
    assert no_torch.returncode == 0, "torch must not be installed in the runtime image"
    store = tmp_path / "data"
    log = tmp_path / "server.log"
    proc, port = start_cmd(py, store, log)
    try:
        wait_healthy(proc, port, log, timeout=120)
        assert healthcheck(py, port) == 0
    finally:
        stop(proc)
