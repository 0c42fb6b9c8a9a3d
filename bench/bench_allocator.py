"""What ``omm3d serve``'s allocator setting (service.server.keep_freed_memory) saves on a sweep's processing.

Child processes, alternately with glibc's default thresholds and with the service's: each renders bench_focus's
35 x 576 x 768 stack, runs shape_from_focus and edge_from_focus once to warm up and then ``--calls`` times, and
reports the median CPU and wall time of a call and its page faults. Alternating pairs of processes make each
ratio a comparison under the same machine load (the setting is process-wide, so it cannot be switched within one).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.benchdoc import publish  # noqa: E402

CHILD = """
import json, resource, sys, time
from bench.bench_focus import make_stack
from processing.eff import edge_from_focus
from processing.sff import shape_from_focus
from service.server import keep_freed_memory
if sys.argv[1] == "kept":
    assert keep_freed_memory()
fs = make_stack()
shape_from_focus(fs.stack, fs.z_um); edge_from_focus(fs.stack, fs.z_um)
rows = []
for _ in range(int(sys.argv[2])):
    f0, c0, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.process_time(), time.perf_counter()
    shape_from_focus(fs.stack, fs.z_um); edge_from_focus(fs.stack, fs.z_um)
    rows.append((time.process_time() - c0, time.perf_counter() - t0,
                 resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0))
print(json.dumps(rows))
"""


def run(mode: str, calls: int) -> list[tuple[float, float, int]]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    done = subprocess.run([sys.executable, "-c", CHILD, mode, str(calls)], cwd=ROOT, env=env, check=True,
                          capture_output=True, text=True)
    return json.loads(done.stdout.splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=6, help="pairs of child processes, run alternately")
    parser.add_argument("--calls", type=int, default=5, help="measured calls per process")
    parser.add_argument("--write", action="store_true", help="update the allocator section of docs/benchmarks.md")
    args = parser.parse_args(argv)
    loads = [os.getloadavg()[0]]
    rows: dict[str, list] = {"default": [], "kept": []}
    cpu_ratio, wall_ratio = [], []
    for _ in range(args.pairs):
        pair = {mode: run(mode, args.calls) for mode in rows}
        for mode, measured in pair.items():
            rows[mode] += measured
        cpu_ratio.append(statistics.median(r[0] for r in pair["kept"]) /
                         statistics.median(r[0] for r in pair["default"]))
        wall_ratio.append(statistics.median(r[1] for r in pair["kept"]) /
                          statistics.median(r[1] for r in pair["default"]))
        loads.append(os.getloadavg()[0])
    lines = ["## Allocator setting of `omm3d serve` (issue 12)", "",
             f"Command: `.venv/bin/python bench/bench_allocator.py --write` ({args.pairs} alternating pairs of "
             f"processes, {args.calls} calls each, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; load "
             f"average {min(loads):.1f}-{max(loads):.1f}). One call: shape_from_focus and edge_from_focus on "
             "bench_focus's 35 x 576 x 768 stack; `kept`: service.server.keep_freed_memory() (glibc mmap "
             "threshold 64 MiB, trim threshold 256 MiB), as `omm3d serve` sets it.", "",
             "| allocator | median CPU s | median wall s | median page faults | CPU vs default (pairs) "
             "| wall vs default (pairs) |", "| --- | ---: | ---: | ---: | --- | --- |"]
    for mode, measured in rows.items():
        cpu, wall, faults = (statistics.median(r[i] for r in measured) for i in range(3))
        ratios = "1" if mode == "default" else (f"{statistics.median(cpu_ratio):.2f} "
                                                f"({min(cpu_ratio):.2f}-{max(cpu_ratio):.2f})")
        walls = "1" if mode == "default" else (f"{statistics.median(wall_ratio):.2f} "
                                               f"({min(wall_ratio):.2f}-{max(wall_ratio):.2f})")
        lines.append(f"| {mode} | {cpu:.3f} | {wall:.3f} | {faults:.0f} | {ratios} | {walls} |")
    publish("\n".join(lines), write=args.write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
