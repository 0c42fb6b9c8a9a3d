"""Per-operation cost of the job store on SQLite: the SQLAlchemy store (issue 15) against the sqlite3 store it
replaced, both in this process, rounds interleaved so that a loaded machine slows both alike.

The baseline is ``service/store.py`` as of :data:`BASELINE` (the last commit with the sqlite3 store), loaded from
git. Each round opens a fresh database per store and runs every operation ``--jobs`` times, the two stores one
after the other (in alternating order); the table gives the median over rounds of each operation's mean time,
and the median and quartiles of the rounds' ratios new/old (paired, so that load that changes between rounds
cancels). With ``--postgres`` it also times the
store on a throw-away PostgreSQL server (tests/postgres_support.py) for reference (no baseline there).

Run: ``.venv/bin/python bench/bench_store.py [--rounds 7] [--jobs 200] [--postgres] [--write]``; ``--write``
replaces the "Job store" section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service import store as new_store  # noqa: E402

from benchdoc import BENCHMARKS_MD, write_section  # noqa: E402

BASELINE = "2cb5b70"
TOTAL = "all of the above, one job each"


def baseline_module() -> types.ModuleType:
    source = subprocess.run(["git", "-C", str(REPO), "show", f"{BASELINE}:service/store.py"], check=True,
                            capture_output=True, text=True).stdout
    module = types.ModuleType("old_store")
    sys.modules["old_store"] = module  # dataclasses look their module up by name
    exec(compile(source, "old_store.py", "exec"), module.__dict__)
    return module


def operations(module: types.ModuleType, n: int) -> list[tuple[str, Callable[[object, list], None]]]:
    """Each operation as it is used: on ``n`` jobs, in a store's life's order."""
    result = module.ResultRecord

    def create(s, ids):
        ids.extend(s.create_job("zsweep", {"kind": "zsweep", "z_um": [0, 10, 20]}, lane="hardware")[0].id
                   for _ in range(n))

    def idempotent(s, ids):
        for i in range(n):
            s.create_job("zsweep", {"kind": "zsweep"}, lane="hardware", idempotency=("key", f"k{i}", "h"))

    def read(s, ids):
        for job_id in ids:
            s.job(job_id)

    def claim(s, ids):
        for _ in ids:
            s.claim_next(lane="hardware")

    def progress(s, ids):
        for i, job_id in enumerate(ids):
            s.set_progress(job_id, "acquiring", i, n, i / n, 1.0)

    def results(s, ids):
        for job_id in ids:
            s.add_result(result(job_id, "depth.tiff", "image/tiff", 1000, "0" * 64, "heights"))

    def finish(s, ids):
        for job_id in ids:
            s.finish(job_id, "succeeded")

    def listing(s, ids):
        for _ in ids:
            s.list_jobs(["succeeded"], limit=50)
    return [("create_job", create), ("create_job (idempotency key)", idempotent), ("job", read),
            ("claim_next", claim), ("set_progress", progress), ("add_result", results), ("finish", finish),
            ("list_jobs (50 of them)", listing)]


def one_round(make: Callable[[Path], object], ops, n: int) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        store = make(Path(tmp))
        ids: list[str] = []
        times = {}
        for name, op in ops:
            start = time.perf_counter()
            op(store, ids)
            times[name] = (time.perf_counter() - start) / n
        store.close()
    # SQLite checkpoints its WAL into the database file at the commit that finds it past 1000 pages; which
    # operation pays for that differs between the stores (their rows differ in width), the whole sequence does not.
    times[TOTAL] = sum(times.values())
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--jobs", type=int, default=200)
    parser.add_argument("--postgres", action="store_true", help="also time the store on a PostgreSQL server")
    parser.add_argument("--write", action="store_true", help="write the section of docs/benchmarks.md")
    args = parser.parse_args()
    old = baseline_module()
    stores = {"old": (old.Store, operations(old, args.jobs)),
              "new": (new_store.Store, operations(new_store, args.jobs))}
    runs: dict[str, list[dict[str, float]]] = {"old": [], "new": []}
    for r in range(args.rounds):
        for label in (("old", "new") if r % 2 == 0 else ("new", "old")):
            make, ops = stores[label]
            runs[label].append(one_round(make, ops, args.jobs))
    names = [*(name for name, _ in stores["new"][1]), TOTAL]
    median = {label: {name: statistics.median(t[name] for t in runs[label]) for name in names} for label in runs}
    if args.postgres:
        median["postgresql"] = postgres_medians(args)
    header = "| operation | sqlite3 store (µs) | SQLAlchemy store (µs) | ratio new/old, median (quartiles) |"
    if args.postgres:
        header += " PostgreSQL, same store (µs) |"
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for name in names:
        ratios = [new[name] / old[name] for old, new in zip(runs["old"], runs["new"])]
        q1, q2, q3 = statistics.quantiles(ratios, n=4)
        row = (f"| {name} | {median['old'][name] * 1e6:.0f} | {median['new'][name] * 1e6:.0f} | "
               f"{q2:.2f} ({q1:.2f}-{q3:.2f}) |")
        if args.postgres:
            row += f" {median['postgresql'][name] * 1e6:.0f} |"
        lines.append(row)
    table = "\n".join(lines)
    print(table)
    if args.write:
        load = open("/proc/loadavg").read().split()[0] if Path("/proc/loadavg").exists() else "?"
        write_section(BENCHMARKS_MD, f"""## Job store (issue 15)

Per-operation time of the job store on SQLite, the SQLAlchemy Core store (one schema for SQLite and PostgreSQL)
against the sqlite3 store it replaced ({BASELINE}), both in one process, {args.rounds} interleaved rounds of
{args.jobs} jobs, median of the rounds' means and of their paired ratios; {platform.processor() or
platform.machine()}, load {load} (2 cores shared with other work: single rounds vary by 2x). SQLite copies its
WAL into the database file (with an fsync) at the commit that finds the WAL past 1000 pages: the new schema's
wider rows and extra indexes move that commit to another operation (set_progress instead of add_result here), so
compare the last row; the index on finished_at (what other instances relay) costs finish its share. The cost is
tens of microseconds per operation; a Z-sweep's slice takes tens of milliseconds and writes its progress once.
`.venv/bin/python bench/bench_store.py --rounds {args.rounds} --jobs {args.jobs}{' --postgres' if args.postgres
                                                                                else ''} --write`

{table}
""")


def postgres_medians(args: argparse.Namespace) -> dict[str, float]:
    from tests.postgres_support import postgres_bin, running_postgres
    bin_dir = postgres_bin()
    if bin_dir is None:
        raise SystemExit("--postgres: the PostgreSQL server binaries (Debian's postgresql) are not installed")
    ops = operations(new_store, args.jobs)
    rounds = []
    with running_postgres(bin_dir) as server:
        for _ in range(args.rounds):
            url = server.database()
            rounds.append(one_round(lambda tmp: new_store.Store(tmp, url), ops, args.jobs))
            server.drop(url)
    return {name: statistics.median(t[name] for t in rounds) for name in rounds[0]}

if __name__ == "__main__":
    main()
