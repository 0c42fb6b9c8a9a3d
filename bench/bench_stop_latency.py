"""Latency of health and of the software stop while the service is busy (issue 18: "stop and health answer within
100 ms under any upload").

Baseline, in this run: the same server idle. Load: a Z-sweep running (768x576 sensor, dense and edge processing,
the simulator rendering on the same cores), and an upload of a 100 000-page TIFF (the issue's row 1 file, 30 MB)
sent again and again. A poller in a process of its own sends ``GET /api/v1/health`` and ``POST .../stop`` then
``POST .../reset`` (``GET /api/v1/instrument`` instead of the stop while a sweep runs, which the stop would end; the
stop during a sweep is timed once per sweep, on sweeps started for it).

Run: ``.venv/bin/python bench/bench_stop_latency.py [--seconds 10]``; writes the "Health and software stop under load"
section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import io
import multiprocessing
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

import httpx
import numpy as np
import tifffile

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench_service import CONFIG  # noqa: E402
from benchdoc import publish  # noqa: E402
from tests.test_api_support import ServerProcess, wait_for  # noqa: E402

SWEEP = {"kind": "zsweep", "z_um": {"start": 0.0, "stop": 300.0, "step": 1.0}, "light": {"A": 50},
         "outputs": ["sff", "eff"]}
POLL_HZ = 20.0


def _poll(url: str, key: str, with_stop: bool, seconds: float, out) -> None:
    """Time health and stop+reset (or the status) at POLL_HZ for ``seconds``; put the lists of ms on ``out``."""
    timings: dict[str, list[float]] = {"health": [], "stop" if with_stop else "status": []}
    with httpx.Client(base_url=url, headers={"X-API-Key": key}, timeout=30) as http:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            started = time.perf_counter()
            http.get("/api/v1/health").raise_for_status()
            timings["health"].append((time.perf_counter() - started) * 1e3)
            started = time.perf_counter()
            if with_stop:
                http.post("/api/v1/instrument/stop", json={"reason": "latency benchmark"}).raise_for_status()
                timings["stop"].append((time.perf_counter() - started) * 1e3)
                http.post("/api/v1/instrument/reset").raise_for_status()
            else:
                http.get("/api/v1/instrument").raise_for_status()
                timings["status"].append((time.perf_counter() - started) * 1e3)
            time.sleep(max(0.0, 1.0 / POLL_HZ - (time.perf_counter() - started)))
    out.put(timings)


def polled(server: ServerProcess, with_stop: bool, seconds: float) -> dict[str, list[float]]:
    out = multiprocessing.Queue()
    poller = multiprocessing.Process(target=_poll, args=(server.url, server.key, with_stop, seconds, out))
    poller.start()
    timings = out.get(timeout=seconds + 120)
    poller.join()
    return timings


def pages_tiff(pages: int = 100_000) -> bytes:
    buffer = io.BytesIO()
    with tifffile.TiffWriter(buffer) as tif:
        for _ in range(pages):
            tif.write(np.zeros((8, 8), np.uint8), photometric="minisblack", contiguous=False)
    return buffer.getvalue()


@contextmanager
def sweeps_running(http: httpx.Client) -> Iterator[None]:
    """Z-sweeps one after another while the block runs; the one running at its end is cancelled and waited for."""
    done = threading.Event()

    def sweeps() -> None:
        while not done.is_set():
            job = http.post("/api/v1/jobs", json=SWEEP).json()["id"]
            wait_for(lambda: done.is_set() or http.get(f"/api/v1/jobs/{job}").json()["state"]
                     in ("succeeded", "failed"), 600, "the sweep to end")

    runner = threading.Thread(target=sweeps, daemon=True)
    runner.start()
    time.sleep(2.0)  # the first sweep homes and starts acquiring
    try:
        yield
    finally:
        done.set()
        runner.join()
        for job in http.get("/api/v1/jobs", params={"state": "running"}).json()["items"]:
            http.post(f"/api/v1/jobs/{job['id']}/cancel")
        wait_for(lambda: not http.get("/api/v1/jobs", params={"state": "running"}).json()["items"], 300,
                 "the last sweep to end")


def stops_during_sweeps(http: httpx.Client, count: int) -> list[float]:
    timings = []
    for _ in range(count):
        job = http.post("/api/v1/jobs", json=SWEEP).json()["id"]
        wait_for(lambda: http.get(f"/api/v1/jobs/{job}").json()["progress"]["done"] >= 5, 120, "the sweep to run")
        started = time.perf_counter()
        http.post("/api/v1/instrument/stop", json={"reason": "latency benchmark"}).raise_for_status()
        timings.append((time.perf_counter() - started) * 1e3)
        wait_for(lambda: http.get(f"/api/v1/jobs/{job}").json()["state"] == "failed", 60, "the sweep to stop")
        http.post("/api/v1/instrument/reset").raise_for_status()
    return timings


def summary(values: list[float]) -> str:
    values = sorted(values)
    p95 = values[min(len(values) - 1, int(0.95 * len(values)))]
    return f"{statistics.median(values):.1f} / {p95:.1f} / {values[-1]:.1f} ms (n={len(values)})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each polled phase")
    parser.add_argument("--no-write", action="store_true", help="print only, do not update docs/benchmarks.md")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="omm3d-latency-"))
    (root / "head.toml").write_text(CONFIG, encoding="utf-8")
    server = ServerProcess(root / "data", root / "head.toml", max_upload_bytes=64 << 20).start()
    rows = []
    try:
        with server.http() as http:
            idle = polled(server, True, args.seconds)
            rows += [("idle", "health", idle["health"]), ("idle", "stop", idle["stop"])]

            with sweeps_running(http):
                sweep = polled(server, False, args.seconds)
            rows += [("Z-sweep running", "health", sweep["health"]), ("Z-sweep running", "status", sweep["status"]),
                     ("Z-sweep running", "stop (ends it)", stops_during_sweeps(http, 5))]

            bomb = pages_tiff()
            done = threading.Event()

            def uploads() -> None:
                with server.http() as uploader:
                    while not done.is_set():
                        uploader.post("/api/v1/uploads", files={"file": ("pages.tif", bomb, "image/tiff")})

            runner = threading.Thread(target=uploads, daemon=True)
            runner.start()
            time.sleep(1.0)
            upload = polled(server, True, args.seconds)
            done.set()
            runner.join()
            rows += [("100 000-page TIFF uploads", "health", upload["health"]),
                     ("100 000-page TIFF uploads", "stop", upload["stop"])]
    finally:
        server.stop()
    base = {name: statistics.median(values) for phase, name, values in rows if phase == "idle"}
    lines = ["## Health and software stop under load (issue 18)", "",
             f"Command: `.venv/bin/python bench/bench_stop_latency.py --seconds {args.seconds:g}` "
             f"({datetime.now(timezone.utc):%Y-%m-%d}, {platform.machine()}, {platform.python_version()}, "
             f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the end). Poller in its own process "
             f"at {POLL_HZ:g} Hz; p50 / p95 / max, and p50 as a ratio of the idle p50 measured first in the same run.",
             "", "| while | request | p50 / p95 / max | p50 / idle p50 |", "| --- | --- | --- | --- |"]
    for phase, name, values in rows:
        ref = base.get(name.split(" ")[0], base["health"] if name == "status" else None)
        ratio = f"{statistics.median(values) / ref:.2f}" if ref else ""
        lines.append(f"| {phase} | {name} | {summary(values)} | {ratio} |")
    lines += ["", "The stop that ends a sweep waits for the frame being grabbed to end and reads the status it returns; "
              "the stage stop and the light off are commanded before that wait."]
    publish("\n".join(lines), write=not args.no_write)


if __name__ == "__main__":
    main()
