"""Processing on a Dask cluster against in-process processing (issue 15).

Two services run at once on bench_service.py's realistic simulated head (768x576 Mono8), each on its own data
directory with one 35-slice Z-sweep of its own: one processes in its own process (the default), the other names a
local ``dask scheduler`` with ``dask worker`` processes (``[processing] address``). Every job reprocesses a sweep
(``sff`` + ``eff``, default options); the two are measured in alternation, so the machine's changing load falls on
both alike.

* Per-job latency through the service: ``POST`` of one reprocess to ``succeeded`` (HTTP, queue, processing, 7
  result files, followed over SSE), median of ``--repeat``; the difference is the cluster path's per-job overhead.
* A batch of ``--jobs`` reprocess jobs submitted at once to each service: time to the first result and to the last.
  One service instance runs one offline job at a time (its offline worker thread), so a second Dask worker does not
  shorten this batch; several processing-only instances (``[jobstore]`` on PostgreSQL) are what fan jobs out.
* The fan-out itself: ``--jobs`` processing steps (:func:`service.kinds.offline.process_stack`) submitted at once
  through :class:`service.executor.DaskExecutor` from as many threads (what as many service instances do), on one
  worker and then on two (one thread each), each run right after the same steps run one after the other in this
  process (the baseline): throughput ratios.

Run: ``.venv/bin/python bench/bench_cluster.py [--jobs 10] [--repeat 3]``; writes the "Processing on a Dask
cluster" section of docs/benchmarks.md (``--no-write``: print only).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench_service import CONFIG, SPEC  # noqa: E402
from benchdoc import write_section  # noqa: E402
from drivers.config import ProcessingConfig  # noqa: E402
from service.client import Client  # noqa: E402
from service.executor import DaskExecutor  # noqa: E402
from service.kinds.offline import process_stack  # noqa: E402
from api_schemas import ProcessingOptions  # noqa: E402
from tests.dask_support import Cluster, Job  # noqa: E402
from tests.test_api_support import ServerProcess  # noqa: E402

OUTPUTS = ["sff", "eff"]


def note(what: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} {what}", file=sys.stderr, flush=True)


def serve(tmp: Path, data: Path, address: str | None) -> ServerProcess:
    config = tmp / f"{data.name}.toml"
    config.write_text(CONFIG + (f'[processing]\naddress = "{address}"\n' if address else ""), encoding="utf-8")
    return ServerProcess(data, config).start()


def reprocess(source: str) -> dict:
    return {"kind": "reprocess", "job": source, "outputs": OUTPUTS}


def sweep(server: ServerProcess) -> str:
    """The source Z-sweep, taken by ``server`` (the in-process path: the head keeps its streaming processing)."""
    with Client(server.url, server.key, timeout_s=300) as client:
        job = client.wait(client.submit(SPEC).id)
        assert job.state == "succeeded", job.error
        client.wait(client.submit(reprocess(job.id)).id)  # warm-up: imports, a worker's first task
    return job.id


def one_job(server: ServerProcess, source: str) -> float:
    """POST-to-succeeded seconds of one reprocess job."""
    with Client(server.url, server.key, timeout_s=300) as client:
        started = time.perf_counter()
        job = client.wait(client.submit(reprocess(source)).id)
        assert job.state == "succeeded", job.error
        return time.perf_counter() - started


def batch(server: ServerProcess, source: str, jobs: int) -> tuple[float, float]:
    """(first, last) result of ``jobs`` reprocess jobs submitted at once, seconds after the first POST."""
    with Client(server.url, server.key, timeout_s=300) as client:
        started = time.perf_counter()
        ids = [client.submit(reprocess(source)).id for _ in range(jobs)]
        ended = []
        for job_id in ids:  # they run in submission order
            job = client.wait(job_id)
            assert job.state == "succeeded", job.error
            ended.append(time.perf_counter() - started)
    return min(ended), max(ended)


def fan_out(executor: DaskExecutor, raw: Path, jobs: int) -> float:
    """Seconds for ``jobs`` processing steps submitted at once from as many threads."""
    errors: list[BaseException] = []

    def step(index: int) -> None:
        try:
            executor.run(Job(f"j_bench{index}"), process_stack, (str(raw), None, None, OUTPUTS, ProcessingOptions(),
                                                                 None), {}, gpu=False,
                         progress=lambda *values: None)
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=step, args=(i,)) for i in range(jobs)]
    started = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if errors:
        raise errors[0]
    return time.perf_counter() - started


def in_process(raw: Path, jobs: int) -> float:
    started = time.perf_counter()
    for _ in range(jobs):
        process_stack(str(raw), None, None, OUTPUTS, ProcessingOptions(), None, progress=lambda *values: None)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--jobs", type=int, default=10)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-write", action="store_true", help="print only, leave docs/benchmarks.md alone")
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        (tmp / "dask").mkdir()
        cluster = Cluster(tmp / "dask")
        servers: list[ServerProcess] = []
        try:
            cluster.worker("w0")
            cluster.client.wait_for_workers(1, timeout=120)
            # Both services at once, each on its data directory with its own sweep, measured in alternation so that
            # the machine's changing load falls on both alike.
            servers = [serve(tmp, tmp / "local", None), serve(tmp, tmp / "cluster", cluster.address)]
            sources = [sweep(server) for server in servers]
            note("one job at a time, alternating")
            single = [[one_job(server, source) for server, source in zip(servers, sources)]
                      for _ in range(args.repeat)]
            note("batches, alternating")
            batches = [batch(server, source, args.jobs) for server, source in zip(servers, sources)]
            raw = tmp / "local" / "jobs" / sources[0] / "raw"
            executor = DaskExecutor(ProcessingConfig(address=cluster.address))
            try:
                note("fan-out, 1 worker, alternating with in-process")
                fan_out(executor, raw, 2)  # warm-up
                one_worker = [(in_process(raw, args.jobs), fan_out(executor, raw, args.jobs)) for _ in range(2)]
                cluster.worker("w1")
                cluster.client.wait_for_workers(2, timeout=120)
                note("fan-out, 2 workers, alternating with in-process")
                fan_out(executor, raw, 2)  # warm-up of the new worker
                two_workers = [(in_process(raw, args.jobs), fan_out(executor, raw, args.jobs)) for _ in range(2)]
            finally:
                executor.close()
        finally:
            for server in servers:
                server.stop()
            cluster.stop()
    local_s = statistics.median(pair[0] for pair in single)
    cluster_s = statistics.median(pair[1] for pair in single)
    local_batch, cluster_batch = batches
    serial_s = statistics.median([pair[0] for pair in one_worker + two_workers])
    one_worker_s = statistics.median(pair[1] for pair in one_worker)
    two_workers_s = statistics.median(pair[1] for pair in two_workers)
    ratio_1 = statistics.median(a / b for a, b in one_worker)
    ratio_2 = statistics.median(a / b for a, b in two_workers)
    load_after = os.getloadavg()[0]
    n = args.jobs
    lines = [
        "## Processing on a Dask cluster (issue 15)",
        "",
        f"Command: `.venv/bin/python bench/bench_cluster.py --jobs {n} --repeat {args.repeat}` "
        f"({datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, load average {load_before:.1f} at the start, {load_after:.1f} at the end).",
        "",
        "Reprocess (sff + eff, default options) of one 35-slice 768x576 Mono8 Z-sweep of bench_service.py's head. "
        "Cluster: `dask scheduler` and `dask worker --nthreads 1` processes on loopback, on this same machine "
        "(the workers read the raw stack from the shared data directory by path).",
        "",
        "| what | in-process (default) | Dask cluster, 1 worker | ratio |",
        "| --- | ---: | ---: | ---: |",
        f"| one reprocess job, POST to `succeeded` (median of {args.repeat}, alternating) | {local_s:.3f} s | {cluster_s:.3f} s "
        f"| {cluster_s / local_s:.2f} |",
        f"| {n} jobs submitted at once to one service: first result | {local_batch[0]:.3f} s | "
        f"{cluster_batch[0]:.3f} s | {cluster_batch[0] / local_batch[0]:.2f} |",
        f"| {n} jobs submitted at once to one service: last result | {local_batch[1]:.3f} s | "
        f"{cluster_batch[1]:.3f} s | {cluster_batch[1] / local_batch[1]:.2f} |",
        "",
        f"Per-job overhead of the cluster path: {cluster_s - local_s:+.3f} s (task submission, the worker reading "
        "the raw stack, the result's ~10 MB of arrays back to the service). One service instance runs its offline "
        "jobs one at a time, so its batch does not get faster with more workers; fanning out takes several "
        "processing-only instances on a shared job store:",
        "",
        f"| {n} processing steps (`process_stack`) at once through `DaskExecutor`, from {n} threads | wall time "
        "| throughput ratio |",
        "| --- | ---: | ---: |",
        f"| in this process, one after the other (baseline, run before each cluster run) | {serial_s:.3f} s | 1.00 |",
        f"| 1 worker | {one_worker_s:.3f} s | {ratio_1:.2f} |",
        f"| 2 workers | {two_workers_s:.3f} s | {ratio_2:.2f} |",
        "",
        f"Ratios: median over two rounds of the baseline's time over the cluster's, each pair run back to back. "
        f"2 workers against 1: {ratio_2 / ratio_1:.2f}x the throughput. On this 2-core machine, shared "
        "with other work (see the load), the service, the scheduler and both workers compete for the same two "
        "cores, so this is a lower bound of what workers on machines of their own give.",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        write_section(REPO / "docs" / "benchmarks.md", text)


if __name__ == "__main__":
    main()
