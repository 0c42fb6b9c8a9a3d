"""A real omm3d server in a child process on loopback, for the API tests (imported by tests/test_api_*.py).

The server runs ``service.server.serve`` exactly as ``omm3d serve`` does, on a free port with its data directory in
a temporary folder, so tests can kill it (SIGKILL, as a crash would) and start it again on the same data.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]

# A small, fast simulated head: 160x120 sensor, fast stage without extra settle.
SMALL_CONFIG = """
name = "test head"
[camera]
exposure_us = 1000
[stage]
velocity_um_s = 5000
settle_s = 0.0
{stage}
[light]
{light}
[optics]
magnification = 5.0
[simulator]
surface = "{surface}"
height_um = {height_um}
sensor_width = 160
sensor_height = 120
seed = 3
"""


def write_config(path: Path, surface: str = "step", height_um: float = 30.0, *, stage: str = "",
                 light: str = "") -> Path:
    """The small head looking at ``surface``; ``stage``/``light`` add TOML lines to those sections."""
    path.write_text(SMALL_CONFIG.format(surface=surface, height_um=height_um, stage=stage, light=light),
                    encoding="utf-8")
    return path


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServerProcess:
    """``omm3d serve`` in a child process; :meth:`start` waits until ``/api/v1/health`` answers."""

    def __init__(self, data_dir: Path, config: Path | None, *, max_upload_bytes: int = 64 << 20,
                 serve_kwargs: dict | None = None, preexec_fn=None) -> None:
        """``serve_kwargs`` are more keyword arguments of ``serve`` (JSON values); ``preexec_fn`` runs in the child
        before the server starts (e.g. to lower a resource limit)."""
        self.data_dir = data_dir
        self.config = config
        self.max_upload_bytes = max_upload_bytes
        self.serve_kwargs = serve_kwargs or {}
        self.preexec_fn = preexec_fn
        self.port = 0
        self.key = ""
        self.proc: subprocess.Popen | None = None
        self.output: list[str] = []

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 90.0) -> "ServerProcess":
        # The free port is only free when asked: on a machine shared with other test runs another process may take
        # it before the server binds. Then the server exits with "address already in use" and another port is
        # tried; an answer from someone else's server on the port is told apart by the key (below).
        deadline, attempts = time.monotonic() + timeout_s, 3
        while True:
            attempts -= 1
            try:
                return self._start(deadline, timeout_s)
            except RuntimeError:
                if not attempts or "address already in use" not in self.log():
                    raise
                self.output.clear()
                self.key = ""  # the next process prints its own

    def _start(self, deadline: float, timeout_s: float) -> "ServerProcess":
        self.port = free_port()
        code = ("import json, sys; from service.server import serve; "
                "serve(sys.argv[1] or None, '127.0.0.1', int(sys.argv[2]), sys.argv[3], "
                "max_upload_bytes=int(sys.argv[4]), log_level='warning', **json.loads(sys.argv[5]))")
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code, str(self.config or ""), str(self.port), str(self.data_dir),
             str(self.max_upload_bytes), json.dumps(self.serve_kwargs)],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=self.preexec_fn,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, args=(lines,), daemon=True).start()
        while not self.key:
            if time.monotonic() > deadline:
                raise RuntimeError(f"server printed no key within {timeout_s} s:\n{self.log()}")
            try:
                line = lines.get(timeout=0.2)
            except queue.Empty:
                if self.proc.poll() is not None and lines.empty():
                    raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}") from None
                continue
            if "admin API key" in line:
                self.key = line.rsplit(" ", 1)[-1].strip()
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            try:
                # An authenticated route: only this server knows the key it printed.
                if httpx.get(f"{self.url}/api/v1/jobs", headers={"X-API-Key": self.key}, timeout=2).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server did not answer within {timeout_s} s:\n{self.log()}")

    def _pump(self, lines: queue.Queue) -> None:
        for line in self.proc.stdout:
            self.output.append(line)
            lines.put(line)

    def log(self) -> str:
        return "".join(self.output[-60:])

    def kill(self) -> None:
        """SIGKILL, as a crash or power cut of the service would."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=10)

    def stop(self) -> None:
        """SIGTERM (what systemd sends), then SIGKILL if it does not exit."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.kill()

    def http(self, key: str | None = None) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30, headers={"X-API-Key": key or self.key})


def wait_for(predicate, timeout_s: float, what: str, interval_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
