"""Processing on a Dask cluster against in-process processing (issue 15).

Two services run at once on bench_service.py's simulated head (Mono8, 768x576 unless ``--width``/``--height`` say
less), each on its own data directory with one 35-slice Z-sweep of its own: one processes in its own process (the
default: one offline job at a time), the other names a local ``dask scheduler`` with ``dask worker`` processes
(``[processing] address``, ``concurrency = 2``: two offline jobs at once, each step a task). Every job reprocesses
a sweep (``sff`` + ``eff``, default options).

* Per-job overhead of the cluster path: ``POST`` of one reprocess to ``succeeded`` (HTTP, queue, processing, the
  result files, followed over SSE), the two services in alternation, median of ``--repeat``.
* Throughput: ``--jobs`` reprocess jobs submitted at once, to the in-process service (the baseline), to the
  cluster's with one worker, then with a second worker joined, then to the in-process service again (so a drift
  of the machine's load shows): jobs per second from the first ``POST`` to the last job's ``finished_at``, and
  the time to the first result.

Run: ``.venv/bin/python bench/bench_cluster.py [--jobs 50] [--repeat 3] [--width 768 --height 576]``; writes the
"Processing on a Dask cluster" section of docs/benchmarks.md (``--no-write``: print only).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench_service import CONFIG, SPEC  # noqa: E402
from benchdoc import publish  # noqa: E402
from service.client import Client  # noqa: E402
from tests.dask_support import Cluster  # noqa: E402
from tests.test_api_support import ServerProcess  # noqa: E402

OUTPUTS = ["sff", "eff"]
CONCURRENCY = 2
"""The cluster service's ``[processing] concurrency``: as many offline jobs at once as the cluster has workers."""


def note(what: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} {what}", file=sys.stderr, flush=True)


def serve(tmp: Path, data: Path, head: str, address: str | None) -> ServerProcess:
    config = tmp / f"{data.name}.toml"
    processing = f'[processing]\naddress = "{address}"\nconcurrency = {CONCURRENCY}\n' if address else ""
    config.write_text(head + processing, encoding="utf-8")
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
    """(first result, last result) of ``jobs`` reprocess jobs submitted at once, seconds after the first POST
    (by the jobs' ``finished_at``: with concurrency they need not end in submission order)."""
    with Client(server.url, server.key, timeout_s=300) as client:
        started = time.time()  # the service's finished_at is this machine's clock too
        ids = [client.submit(reprocess(source)).id for _ in range(jobs)]
        done = [client.wait(job_id) for job_id in ids]
    failed = [(job.id, job.error) for job in done if job.state != "succeeded"]
    assert not failed, failed
    ended = [job.finished_at.timestamp() - started for job in done]
    return min(ended), max(ended)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--jobs", type=int, default=50)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--width", type=int, default=768, help="sensor width of the simulated head (px)")
    parser.add_argument("--height", type=int, default=576, help="sensor height of the simulated head (px)")
    parser.add_argument("--no-write", action="store_true", help="print only, leave docs/benchmarks.md alone")
    args = parser.parse_args()
    head = CONFIG.replace("sensor_width = 768", f"sensor_width = {args.width}").replace(
        "sensor_height = 576", f"sensor_height = {args.height}")
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        (tmp / "dask").mkdir()
        cluster = Cluster(tmp / "dask", {"PYTHONPATH": str(REPO)})
        servers: list[ServerProcess] = []
        try:
            cluster.worker("w0", "--preload", "service.kinds.offline")  # the processing imported as it starts
            cluster.client.wait_for_workers(1, timeout=120)
            servers = [serve(tmp, tmp / "local", head, None), serve(tmp, tmp / "cluster", head, cluster.address)]
            local, remote = servers
            sources = [sweep(server) for server in servers]
            note("one job at a time, alternating")
            single = [[one_job(server, source) for server, source in zip(servers, sources)]
                      for _ in range(args.repeat)]
            note(f"{args.jobs} jobs in process")
            baseline = [batch(local, sources[0], args.jobs)]
            note(f"{args.jobs} jobs on 1 worker")
            one_worker = batch(remote, sources[1], args.jobs)
            cluster.worker("w1", "--preload", "service.kinds.offline")
            cluster.client.wait_for_workers(2, timeout=120)
            one_job(remote, sources[1])  # the new worker's first task (and a cached stack) out of the batch
            note(f"{args.jobs} jobs on 2 workers")
            two_workers = batch(remote, sources[1], args.jobs)
            note(f"{args.jobs} jobs in process again")
            baseline.append(batch(local, sources[0], args.jobs))
        finally:
            for server in servers:
                server.stop()
            cluster.stop()
    load_after = os.getloadavg()[0]
    n = args.jobs
    local_s = statistics.median(pair[0] for pair in single)
    cluster_s = statistics.median(pair[1] for pair in single)
    rate = {what: n / last for what, (_, last) in
            (("in-process, before", baseline[0]), ("in-process, after", baseline[1]), ("1 worker", one_worker),
             ("2 workers", two_workers))}
    base_rate = statistics.mean([rate["in-process, before"], rate["in-process, after"]])
    rows = [("in-process (default), before the cluster runs", baseline[0]),
            (f"Dask cluster, 1 worker, concurrency {CONCURRENCY}", one_worker),
            (f"Dask cluster, 2 workers, concurrency {CONCURRENCY}", two_workers),
            ("in-process (default), after the cluster runs", baseline[1])]
    names = ["in-process, before", "1 worker", "2 workers", "in-process, after"]
    lines = [
        "## Processing on a Dask cluster (issue 15)",
        "",
        f"Command: `.venv/bin/python bench/bench_cluster.py --jobs {n} --repeat {args.repeat} --width {args.width} "
        f"--height {args.height}` ({datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.machine()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}, load average {load_before:.1f} at the start, "
        f"{load_after:.1f} at the end).",
        "",
        f"Reprocess (sff + eff, default options) of one 35-slice {args.width}x{args.height} Mono8 Z-sweep of "
        "bench_service.py's head. Cluster: `dask scheduler` and `dask worker --nthreads 1` processes on loopback, "
        "on this same machine (the workers read the raw stack from the service's data directory by path)."
        + ("" if (args.width, args.height) == (768, 576) else
           f" Smaller than the head's 768x576 ({args.width * args.height / (768 * 576):.0%} of its pixels, about "
           "that share of the processing) to keep the four batches within minutes on this machine."),
        "",
        "| one reprocess job, POST to `succeeded` | in-process (default) | Dask cluster, 1 worker | ratio |",
        "| --- | ---: | ---: | ---: |",
        f"| median of {args.repeat}, the two services alternating | {local_s:.3f} s | {cluster_s:.3f} s | "
        f"{cluster_s / local_s:.2f} |",
        "",
        f"Per-job overhead of the cluster path: {cluster_s - local_s:+.3f} s (task submission, the worker reading "
        "the raw stack, the result's arrays back to the service).",
        "",
        f"| {n} reprocess jobs submitted at once to one service | first result | last result | jobs/s | "
        "throughput / in-process |",
        "| --- | ---: | ---: | ---: | ---: |",
        *(f"| {label} | {first:.2f} s | {last:.2f} s | {rate[key]:.3f} | {rate[key] / base_rate:.2f} |"
          for (label, (first, last)), key in zip(rows, names)),
        "",
        f"Throughput ratios against the mean of the two in-process batches; 2 workers against 1: "
        f"{rate['2 workers'] / rate['1 worker']:.2f}x; the two in-process batches differ by "
        f"{abs(rate['in-process, after'] / rate['in-process, before'] - 1):.0%}, the machine's drift. The "
        f"cluster's service runs {CONCURRENCY} offline jobs at once (`[processing] concurrency`): with one worker "
        "the second job's step waits at the worker while the service writes the first one's results, with two "
        "both steps run. On this 2-core machine, shared with other work (see the load), the services, the "
        "scheduler and both workers compete for the same two cores, so a second worker here gives a lower bound "
        "of what workers on machines of their own give.",
        "",
    ]
    publish("\n".join(lines), write=not args.no_write)


if __name__ == "__main__":
    main()
