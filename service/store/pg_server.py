"""A throw-away local PostgreSQL server (initdb + pg_ctl) for the tests and the load test.

`LocalPostgres` makes a cluster in a fresh temporary directory, serves it on 127.0.0.1 at a
free port (trust authentication, loopback only) and removes it on `stop`.  Run as root, it
runs the server as the `postgres` system user, or `nobody` where there is none (PostgreSQL
refuses to run as root).  The
binaries are looked up in `$CAS6D_PG_BIN`, Debian's `/usr/lib/postgresql/<major>/bin`, then
`PATH`.
"""

from __future__ import annotations

import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path


def find_pg_bin() -> Path | None:
    """The directory holding `initdb` and `pg_ctl`, or None when PostgreSQL is absent."""
    candidates = []
    if os.environ.get("CAS6D_PG_BIN"):
        candidates.append(Path(os.environ["CAS6D_PG_BIN"]))
    debian = Path("/usr/lib/postgresql")
    if debian.is_dir():
        candidates += sorted((p / "bin" for p in debian.iterdir()), reverse=True)
    found = shutil.which("initdb")
    if found:
        candidates.append(Path(found).resolve().parent)
    for d in candidates:
        if (d / "initdb").is_file() and (d / "pg_ctl").is_file():
            return d
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalPostgres:
    """`start()` → a running server at `url`; `stop()` stops it and deletes its files.

    `durable=False` turns off fsync and synchronous commit (tests: faster, and the data dies
    with the directory anyway)."""

    def __init__(self, *, durable: bool = False, bin_dir: Path | None = None) -> None:
        self.bin_dir = bin_dir or find_pg_bin()
        if self.bin_dir is None:
            raise FileNotFoundError("PostgreSQL binaries (initdb, pg_ctl) not found")
        self.durable = durable
        self.root: Path | None = None
        self.port = 0
        self._user: str | None = None
        self._group: int | None = None

    @property
    def data_dir(self) -> Path:
        assert self.root is not None
        return self.root / "data"

    @property
    def url(self) -> str:
        return f"postgresql://cas6d@127.0.0.1:{self.port}/postgres"

    def _run(self, *args: str, timeout: float = 60.0) -> None:
        r = subprocess.run([str(self.bin_dir / args[0]), *args[1:]], user=self._user,
                           group=self._group, extra_groups=[] if self._user else None,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=timeout,
                           cwd=self.root)
        if r.returncode != 0:
            raise RuntimeError(f"{args[0]} failed ({r.returncode}): "
                               f"{r.stdout.decode(errors='replace')[-2000:]}")

    def start(self, timeout: float = 60.0) -> LocalPostgres:
        """Make the cluster in a new temporary directory and start the server."""
        self.root = Path(tempfile.mkdtemp(prefix="cas6d-pg-"))
        if os.geteuid() == 0:  # PostgreSQL refuses root: run it as postgres (or nobody)
            try:
                pw = pwd.getpwnam("postgres")
            except KeyError:
                pw = pwd.getpwnam("nobody")
            os.chown(self.root, pw.pw_uid, pw.pw_gid)
            self._user, self._group = pw.pw_name, pw.pw_gid
        self._run("initdb", "-D", str(self.data_dir), "-A", "trust", "-U", "cas6d", "-E", "UTF8",
                  "--no-sync", "--no-instructions")
        self.port = _free_port()
        return self.start_server(timeout)

    def start_server(self, timeout: float = 60.0) -> LocalPostgres:
        """Start the server on the existing cluster (after `stop_server`), same port."""
        opts = [f"-p {self.port}", "-c listen_addresses=127.0.0.1",
                f"-c unix_socket_directories={self.root}", "-c max_connections=200"]
        if not self.durable:
            opts += ["-c fsync=off", "-c synchronous_commit=off", "-c full_page_writes=off"]
        self._run("pg_ctl", "-D", str(self.data_dir), "-l", str(self.root / "server.log"),
                  "-w", "-t", str(int(timeout)), "-o", " ".join(opts), "start",
                  timeout=timeout + 10)
        return self

    def stop_server(self) -> None:
        """Stop the server (fast shutdown: clients disconnected, data flushed), keeping the
        cluster."""
        if self.root is not None and (self.data_dir / "postmaster.pid").exists():
            self._run("pg_ctl", "-D", str(self.data_dir), "-m", "fast", "-w", "stop")

    def log(self) -> str:
        p = None if self.root is None else self.root / "server.log"
        return p.read_text(errors="replace")[-4000:] if p is not None and p.is_file() else ""

    def stop(self) -> None:
        """Stop the server and delete the cluster."""
        if self.root is None:
            return
        try:
            self.stop_server()
        finally:
            shutil.rmtree(self.root, ignore_errors=True)
            self.root = None

    def create_database(self, name: str) -> str:
        """A new empty database on this server; returns its URL."""
        import psycopg

        with psycopg.connect(self.url, autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url.rsplit("/", 1)[0] + f"/{name}"

    def wait_ready(self, timeout: float = 10.0) -> None:
        import psycopg

        deadline = time.monotonic() + timeout
        while True:
            try:
                with psycopg.connect(self.url, connect_timeout=2):
                    return
            except psycopg.OperationalError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def __enter__(self) -> LocalPostgres:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
