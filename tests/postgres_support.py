"""A real PostgreSQL server for the job store's tests: Debian's ``initdb`` + ``pg_ctl`` in a temporary directory,
listening on a unix socket in that directory only (no TCP port to collide with other test runs).

CI runs as root and ``initdb`` refuses root, so the server's commands run as the ``postgres`` user (which Debian's
``postgresql`` package creates) when the tests run as root. Without the binaries the tests that need the server
skip with the reason, except in CI (``CI=true``), where they fail: there ``.ci/run`` installs them.
"""

from __future__ import annotations

import glob
import os
import pwd
import secrets
import shutil
import subprocess
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import psycopg
import pytest


def postgres_bin() -> Path | None:
    """The newest installed server's binaries directory (``/usr/lib/postgresql/N/bin``), or ``None``."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[-3]))
    return Path(found[-1]).parent if found else None


class PostgresServer:
    """One cluster in ``root``; :meth:`database` makes a fresh, empty database and returns its SQLAlchemy URL."""

    def __init__(self, bin_dir: Path, root: Path) -> None:
        self.bin_dir = bin_dir
        self.root = root
        self.data = root / "data"

    def _run(self, *command: str) -> None:
        argv = [str(self.bin_dir / command[0]), *command[1:]]
        if os.geteuid() == 0:
            argv = ["runuser", "-u", "postgres", "--", *argv]
        done = subprocess.run(argv, capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            log = self.root / "server.log"
            raise RuntimeError(f"{' '.join(argv)} failed ({done.returncode}): {done.stdout}{done.stderr}"
                               f"{log.read_text() if log.exists() else ''}")

    def start(self) -> "PostgresServer":
        # --no-sync and fsync=off: a throw-away cluster need not survive power loss, and fsyncs would dominate the
        # tests' time. Trust authentication: only this machine's users can reach a socket in a 0700 directory.
        self._run("initdb", "-D", str(self.data), "-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync")
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.root / "server.log"), "-w", "-t", "60", "-o",
                  f"-k {self.root} -c listen_addresses='' -c fsync=off -c max_connections=200", "start")
        return self

    def stop(self) -> None:
        self._run("pg_ctl", "-D", str(self.data), "-m", "fast", "-w", "stop")

    def _admin(self) -> psycopg.Connection:
        return psycopg.connect(host=str(self.root), user="postgres", dbname="postgres", autocommit=True)

    def database(self) -> str:
        name = f"t_{secrets.token_hex(6)}"
        with self._admin() as conn:
            conn.execute(f"CREATE DATABASE {name}")
        return f"postgresql://postgres@/{name}?host={self.root}"

    def drop(self, url: str) -> None:
        name = url.split("/")[3].split("?")[0]
        with self._admin() as conn:
            conn.execute(f"DROP DATABASE {name} WITH (FORCE)")


@contextmanager
def running_postgres(bin_dir: Path) -> Iterator[PostgresServer]:
    """A server started in a fresh temporary directory, stopped and removed afterwards."""
    # Not under pytest's tmp_path: that is root's 0700 directory, which the postgres user cannot enter; short, for
    # the socket path's 107-byte limit.
    root = Path(tempfile.mkdtemp(prefix="omm3d-pg-"))
    if os.geteuid() == 0:
        user = pwd.getpwnam("postgres")
        os.chown(root, user.pw_uid, user.pw_gid)
    server = PostgresServer(bin_dir, root)
    try:
        server.start()
        try:
            yield server
        finally:
            server.stop()
    finally:
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="session")
def postgres() -> Iterator[PostgresServer]:
    """A server for the test session (of this pytest worker)."""
    bin_dir = postgres_bin()
    if bin_dir is None:
        reason = "PostgreSQL server binaries (Debian's postgresql package) are not installed"
        if os.environ.get("CI") == "true":
            pytest.fail(f"{reason}; .ci/run installs them in CI")
        pytest.skip(reason)
    with running_postgres(bin_dir) as server:
        yield server
