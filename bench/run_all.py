"""Run every benchmark with the command its section of docs/benchmarks.md names, each writing its own section.

``make bench`` runs this. The benchmarks share the CPU with nothing else while they run one after another; the
whole set takes one to two hours on a 2-core machine (AFVA's training dominates). ``--only`` picks some,
``--list`` prints the commands without running them.

Every ``bench/bench_*.py`` must appear in :data:`BENCHMARKS` (tests/test_bench_entry.py checks it), so a new
benchmark cannot be left out of ``make bench``.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# name -> the argument lists of its runs, in order; each run writes the benchmark's section of docs/benchmarks.md
# (the AFVA benchmark measures its parts separately and writes them together at the end).
BENCHMARKS: dict[str, list[list[str]]] = {
    "sim": [["--repeats", "15", "--threads", "2"]],
    "focus": [["--write"]],
    "allocator": [["--write"]],
    "realtex": [["--write"]],
    "realoptics": [["--write"]],
    "lightfield": [["--repeats", "3", "--threads", "2"]],
    "service": [["--repeat", "5"]],
    "superres": [["--threads", "2", "--repeat", "3", "--bursts", "10"]],
    "afva": [["accuracy"], ["realtex"], ["lightfield"], ["repeat"], ["cost"], ["--write"]],
    "stop_latency": [["--seconds", "10"]],
    "store": [["--rounds", "15", "--jobs", "200", "--postgres", "--write"]],
    "load": [["--clients", "50", "--seconds", "30"]],
    "cluster": [["--jobs", "50", "--repeat", "3", "--width", "384", "--height", "288"]],
}


def commands(names: list[str]) -> list[list[str]]:
    """The command lines of the named benchmarks, in run order."""
    return [[sys.executable, f"bench/bench_{name}.py", *args] for name in names for args in BENCHMARKS[name]]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", nargs="+", choices=list(BENCHMARKS), default=list(BENCHMARKS),
                        help="run only these benchmarks")
    parser.add_argument("--list", action="store_true", help="print the commands, run nothing")
    args = parser.parse_args(argv)
    failed = []
    for command in commands(args.only):
        shown = shlex.join(command[1:])
        if args.list:
            print(shown)
            continue
        print(f"run_all: {shown}", flush=True)
        started = time.monotonic()
        code = subprocess.call(command, cwd=ROOT)
        print(f"run_all: exit {code} after {time.monotonic() - started:.0f} s", flush=True)
        if code:
            failed.append(shown)
    if failed:
        print("run_all: failed: " + "; ".join(failed), file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
