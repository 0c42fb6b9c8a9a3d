"""Read latency of the API for 50 clients while a Z-sweep runs (issue 18: "50 clients reading /jobs, /instrument and
an SSE stream while a sweep runs ... get reads to p99 <= 250 ms under that load").

Baseline, in this run: the same clients against the idle server. Load: Z-sweeps one after another (768x576 sensor,
dense and edge processing, the simulator rendering on the same cores). The clients run in a process of their own,
on asyncio: each of ``--clients`` loops over ``GET /api/v1/jobs`` and ``GET /api/v1/instrument`` at its own pace
(``--interval-s`` between requests), and every fifth follows the running job's SSE stream, reconnecting when it
ends. Latency = request sent to the body read, after one untimed request of each kind per client (its connection
opened); p50 / p95 / p99 / max per request kind.

Run: ``.venv/bin/python bench/bench_load.py [--clients 50 --seconds 20]``; writes the "API reads under load" section
of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import os
import platform
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench_service import CONFIG  # noqa: E402
from bench_stop_latency import SWEEP, sweeps_running  # noqa: E402
from benchdoc import publish  # noqa: E402
from tests.test_api_support import ServerProcess, wait_for  # noqa: E402

READS = ("/api/v1/jobs", "/api/v1/instrument")
SSE_SHARE = 5  # every fifth client also follows the running job's events


async def _client(http: httpx.AsyncClient, index: int, end: float, interval_s: float,
                  timings: dict[str, list[float]], errors: list[str]) -> None:
    await asyncio.sleep(interval_s * index / 50)  # spread the clients' first requests over one interval
    for path in READS:  # untimed: opening the client's connection is not a read
        await http.get(path)
    while time.monotonic() < end:
        for path in READS:
            started = time.perf_counter()
            try:
                (await http.get(path)).raise_for_status()
                timings[path].append((time.perf_counter() - started) * 1e3)
            except httpx.HTTPError as exc:
                errors.append(f"{path}: {exc!r}")
            await asyncio.sleep(interval_s)


async def _follower(http: httpx.AsyncClient, end: float, events: list[int], errors: list[str]) -> None:
    while time.monotonic() < end:
        running = (await http.get("/api/v1/jobs", params={"state": "running"})).json()["items"]
        if not running:
            await asyncio.sleep(0.5)
            continue
        try:
            async with http.stream("GET", f"/api/v1/jobs/{running[0]['id']}/events",
                                   timeout=httpx.Timeout(30, read=max(1.0, end - time.monotonic()))) as stream:
                async for line in stream.aiter_lines():
                    events[0] += line.startswith("event:")
                    if time.monotonic() > end:
                        break
        except httpx.ReadTimeout:
            break
        except httpx.HTTPError as exc:
            errors.append(f"events: {exc!r}")


async def _clients(url: str, key: str, clients: int, seconds: float, interval_s: float) -> dict:
    timings: dict[str, list[float]] = {path: [] for path in READS}
    errors: list[str] = []
    events = [0]
    limits = httpx.Limits(max_connections=clients + clients // SSE_SHARE + 4)
    async with httpx.AsyncClient(base_url=url, headers={"X-API-Key": key}, timeout=30, limits=limits) as http:
        end = time.monotonic() + seconds
        tasks = [_client(http, i, end, interval_s, timings, errors) for i in range(clients)]
        tasks += [_follower(http, end, events, errors) for _ in range(clients // SSE_SHARE)]
        await asyncio.gather(*tasks)
    return {"timings": timings, "errors": errors, "events": events[0]}


def _run_clients(url: str, key: str, clients: int, seconds: float, interval_s: float, out) -> None:
    out.put(asyncio.run(_clients(url, key, clients, seconds, interval_s)))


def measured(server: ServerProcess, args: argparse.Namespace) -> dict:
    out = multiprocessing.Queue()
    process = multiprocessing.Process(target=_run_clients, args=(server.url, server.key, args.clients, args.seconds,
                                                                 args.interval_s, out))
    process.start()
    result = out.get(timeout=args.seconds + 300)
    process.join()
    return result


def percentiles(values: list[float]) -> str:
    p50, p95, p99 = np.percentile(values, [50, 95, 99])
    return f"{p50:.1f} / {p95:.1f} / {p99:.1f} / {max(values):.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--seconds", type=float, default=20.0, help="length of each phase")
    parser.add_argument("--interval-s", type=float, default=0.5, help="pause of each client between requests")
    parser.add_argument("--no-write", action="store_true", help="print only, do not update docs/benchmarks.md")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="omm3d-load-"))
    (root / "head.toml").write_text(CONFIG, encoding="utf-8")
    server = ServerProcess(root / "data", root / "head.toml").start()
    try:
        with server.http() as http:
            http.post("/api/v1/jobs", json={**SWEEP, "z_um": {"start": 0.0, "stop": 12.0, "step": 6.0}})
            wait_for(lambda: not http.get("/api/v1/jobs", params={"state": ["queued", "running"]}).json()["items"],
                     120, "a first short sweep (homing, a job in the list)")
            idle = measured(server, args)
            with sweeps_running(http):
                busy = measured(server, args)
    finally:
        server.stop()
    lines = ["## API reads under load (issue 18)", "",
             f"Command: `.venv/bin/python bench/bench_load.py --clients {args.clients} --seconds {args.seconds:g} "
             f"--interval-s {args.interval_s:g}` ({datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, "
             f"{platform.machine()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the end). "
             f"{args.clients} asyncio clients in one process of their own, each reading `/api/v1/jobs` then "
             f"`/api/v1/instrument` with {args.interval_s:g} s between requests, and {args.clients // SSE_SHARE} "
             "following the running job's SSE stream; the server, the simulator and the clients share the cores. "
             "Latency in ms: p50 / p95 / p99 / max; ratio = p99 over the idle p99 of the same run. Goal (issue 18): "
             "reads at p99 <= 250 ms while a sweep runs.", "",
             "| while | request | requests | p50 / p95 / p99 / max (ms) | p99 / idle p99 | errors | SSE events |",
             "| --- | --- | ---: | --- | ---: | ---: | ---: |"]
    for phase, result in (("idle", idle), ("Z-sweeps running", busy)):
        for path in READS:
            values = result["timings"][path]
            ratio = np.percentile(values, 99) / np.percentile(idle["timings"][path], 99)
            lines.append(f"| {phase} | `GET {path.removeprefix('/api/v1')}` | {len(values)} | {percentiles(values)} "
                         f"| {ratio:.2f} | {len(result['errors'])} | {result['events']} |")
    publish("\n".join(lines), write=not args.no_write)
    if busy["errors"] or idle["errors"]:
        print("errors:", *(idle["errors"] + busy["errors"])[:10], sep="\n  ")


if __name__ == "__main__":
    main()
