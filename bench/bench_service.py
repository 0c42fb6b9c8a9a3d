"""Overhead of the measurement service over the bare acquisition of a 35-slice Z-sweep (issue 4).

Baseline, in this process: the simulated instrument with realistic timings (768x576 sensor, stage at 1 mm/s with
the controller's 20 ms settle plus 10 ms configured settle, 2 ms exposure), and the plainest loop that acquires
the sweep: move and wait, settle, grab, for each of the 35 heights. Nothing is written or processed.

Service: the same configuration served by ``omm3d serve`` in a child process; the time from ``POST /api/v1/jobs``
to the job reported ``succeeded`` (acquisition, raw data written, dense + edge processing, every result file
written), followed over SSE with the client. Also reported: the latency from the last frame to the results.

Run: ``.venv/bin/python bench/bench_service.py [--repeat 3]``; writes the "Service" section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from drivers.config import load_config  # noqa: E402
from drivers.instrument import Instrument  # noqa: E402
from service.client import Client  # noqa: E402
from tests.test_api_support import ServerProcess  # noqa: E402

from benchdoc import publish  # noqa: E402

CONFIG = """
name = "benchmark head"
[camera]
exposure_us = 2000
[stage]
velocity_um_s = 1000
settle_s = 0.01
[simulator]
surface = "pyramids"
height_um = 100
sensor_width = 768
sensor_height = 576
"""
Z_UM = {"start": 0.0, "stop": 204.0, "step": 6.0}  # 35 slices
SPEC = {"kind": "zsweep", "z_um": Z_UM, "exposure_us": 2000, "light": {"A": 50}, "outputs": ["sff", "eff"]}


def bare_acquisition_s(config_path: Path) -> float:
    instrument = Instrument.from_config(load_config(config_path))
    instrument.open()
    try:
        with instrument.session("bench") as head:
            head.stage.home()
            head.light.apply({"A": 50})
            heights = [Z_UM["start"] + i * Z_UM["step"] for i in range(35)]
            head.stage.move_and_wait(heights[0], timeout_s=10)
            started = time.perf_counter()
            for z in heights:
                head.stage.move_and_wait(z, timeout_s=10)
                head.settle()
                head.camera.grab(1, timeout_s=5)
            return time.perf_counter() - started
    finally:
        instrument.close()


def service_run(client: Client, data_dir: Path) -> tuple[float, float]:
    """(submit to succeeded, last frame to succeeded) in seconds."""
    started = time.perf_counter()
    job = client.submit(SPEC)
    done = client.wait(job.id)
    total_s = time.perf_counter() - started
    if done.state != "succeeded":
        raise RuntimeError(f"benchmark job {done.state}: {done.error}")
    acquisition = json.loads((data_dir / "jobs" / job.id / "raw" / "acquisition.json").read_text())
    last_frame_s = acquisition["slices"][-1]["host_time_s"]
    return total_s, done.finished_at.timestamp() - last_frame_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-write", action="store_true", help="print only, leave docs/benchmarks.md alone")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "bench.toml"
        config.write_text(CONFIG, encoding="utf-8")
        bare = [bare_acquisition_s(config) for _ in range(args.repeat)]
        server = ServerProcess(Path(tmp) / "data", config).start()
        try:
            with Client(server.url, server.key, timeout_s=120) as client:
                client.wait(client.submit({**SPEC, "z_um": [0, 6, 12]}).id)  # warm-up: homing, imports
                runs = [service_run(client, server.data_dir) for _ in range(args.repeat)]
        finally:
            server.stop()
    bare_s = statistics.median(bare)
    service_s = statistics.median(r[0] for r in runs)
    latency_s = statistics.median(r[1] for r in runs)
    lines = [
        "## Service (issue 4)",
        "",
        f"Command: `.venv/bin/python bench/bench_service.py --repeat {args.repeat}` "
        f"({datetime.now(timezone.utc):%Y-%m-%d}, {platform.processor() or platform.machine()}, "
        f"{platform.python_version()}).",
        "",
        "35-slice Z-sweep (0..204 µm, 6 µm step) on the simulated head with realistic timings: 768x576 Mono8, "
        "stage 1 mm/s + 20 ms controller settle + 10 ms configured settle, 2 ms exposure; outputs sff + eff.",
        "",
        "| what | median of runs | ratio to bare acquisition |",
        "| --- | --- | --- |",
        f"| bare acquisition loop (move, settle, grab; in-process) | {bare_s:.3f} s | 1.00 |",
        f"| service: POST to `succeeded` (HTTP, queue, raw data, processing, 7 result files) | {service_s:.3f} s "
        f"| {service_s / bare_s:.2f} |",
        f"| of which after the last frame (finish processing, export, report) | {latency_s:.3f} s "
        f"| {latency_s / bare_s:.2f} |",
        "",
        "The overhead is mostly CPU shared with the simulator on this 2-core machine: processing (about 7 ms per "
        "slice) runs while the simulated camera renders the next frame, which real hardware would not ask of the "
        "CPU. Raw-data writes (two fsynced files per slice) overlap the next stage move. Runs on a busy machine "
        "vary: runs of the same command gave ratios of 1.08-1.34 (2026-12-12, load 5-9) and 1.15-1.22 (2026-12-15, "
        "load ~1, where the bare loop is faster); the code of 2026-12-12 measured back to back with today's gave "
        "1.15-1.16 against 1.18.",
        "",
    ]
    publish("\n".join(lines), write=not args.no_write)


if __name__ == "__main__":
    main()
