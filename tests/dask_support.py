"""A real Dask cluster on loopback for the tests and bench/bench_cluster.py: ``dask scheduler`` and ``dask worker``
processes (each worker under its nanny, which restarts a killed one), their output in ``log_dir``; and the part of a
job that the executor reads."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

from tests.test_api_support import REPO, free_port

DASK = str(Path(sys.executable).with_name("dask"))
WORKER_ENV = {"DASK_CONFIG": str(REPO / "deploy" / "dask")}
"""The Dask configuration deploy/compose.yaml gives the cluster: deploy/dask/omm3d.yaml (the worker processes
without Dask's MALLOC_TRIM_THRESHOLD_, which made the processing ~5x slower)."""


class Job:
    """What :class:`service.executor.DaskExecutor` and :class:`~service.executor.InProcess` read of a
    :class:`service.queue.JobContext`: its id, its warnings, the phases it was set to, whether to stop (set
    :attr:`stop`)."""

    def __init__(self, job_id: str = "j_test") -> None:
        self.id = job_id
        self.stop = threading.Event()
        self.warnings: list[str] = []
        self.phases: list[str] = []

    def cancelled(self) -> bool:
        return self.stop.is_set()

    def warn(self, message: str) -> None:
        self.warnings.append(message)

    def set_phase(self, phase: str) -> None:
        self.phases.append(phase)


def stop(procs: list[subprocess.Popen]) -> None:
    """SIGTERM, then SIGKILL for a process that has not exited within 20 s."""
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs:
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


class Cluster:
    """A scheduler on a free loopback port; :meth:`worker` adds workers; :meth:`stop` ends them all.

    ``env`` is added to every process's environment (Dask settings as ``DASK_...`` variables, ``PYTHONPATH``).
    """

    def __init__(self, log_dir: Path, env: dict[str, str] | None = None) -> None:
        from distributed import Client

        self.log_dir = log_dir
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **WORKER_ENV, **(env or {})}
        port = free_port()
        self.address = f"tcp://127.0.0.1:{port}"
        self.procs = [self._spawn("scheduler", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                  "--no-dashboard")]
        try:
            self.client = Client(self.address, timeout=60, set_as_default=False)
        except BaseException:
            stop(self.procs)
            raise

    def _spawn(self, name: str, *argv: str) -> subprocess.Popen:
        log = (self.log_dir / f"{name}.log").open("w")
        return subprocess.Popen([DASK, *argv], cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=self.env)

    def worker(self, name: str, *extra: str) -> subprocess.Popen:
        """One worker of one thread named ``name`` (``extra``: e.g. ``--resources GPU=1``)."""
        proc = self._spawn(name, "worker", self.address, "--name", name, "--nthreads", "1", "--host", "127.0.0.1",
                           "--no-dashboard", "--death-timeout", "60", *extra)
        self.procs.append(proc)
        return proc

    def running(self, key_part: str) -> list[str]:
        """The workers processing a task whose key contains ``key_part``."""
        return [w for w, keys in self.client.processing().items() if any(key_part in str(k) for k in keys)]

    def workers(self) -> dict[str, str]:
        """Address -> name of the connected workers."""
        return {w: info["name"] for w, info in self.client.scheduler_info(n_workers=-1)["workers"].items()}

    def stop(self) -> None:
        self.client.close()
        stop(list(reversed(self.procs)))
