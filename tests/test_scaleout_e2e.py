"""Scale-out end to end (issue 15, "Show it works"): every part a real process on loopback.

A PostgreSQL server (tests/postgres_support.py) holds the one job store; moto's S3 server (tests/s3_support.py) is
the object store of record; ``dask scheduler`` and two ``dask worker`` processes are the cluster; two ``omm3d
serve`` processes with data directories of their own share all three: the head's instance (simulated instrument,
``[jobstore] head = "h1"``) and a processing-only instance (``hardware = false``, ``[processing] concurrency = 2``).

The head takes Z-sweeps and publishes them to the bucket; a batch of reprocess jobs of those sweeps, submitted
through both instances (some twice, with the same idempotency key), is claimed by both and fans out over both
workers (the processing-only instance reads the raw stacks from the bucket, not from the head's disk); one worker
is killed with SIGKILL while it processes. Every job then has succeeded exactly once: one job per idempotency key,
one processing task per job that reached a result, one set of result rows per job, the results bit-identical to
the head's own streamed processing of the sweep and in the bucket under their recorded checksums.

And the relay between instances: a job queued for a head no instance runs, followed through the head's instance
and cancelled through the other, ends the follower's event stream with that final state.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import signal
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import psycopg
import pytest
import tifffile

from service.client import Client
from tests.postgres_support import postgres  # noqa: F401  (the session's server, a fixture)
from tests.s3_support import s3  # noqa: F401  (the session's server, a fixture)
from tests.test_api_support import REPO, ServerProcess, wait_for, write_config

pytest.importorskip("distributed")
from service.executor import TOPIC  # noqa: E402
from tests.dask_support import Cluster  # noqa: E402  (needs distributed)

pytestmark = pytest.mark.slow

LEASE_S = 2.0
"""Short leases: the relay of another instance's jobs runs at every heartbeat, min(lease_s / 4, 1 s)."""
SWEEP = {"kind": "zsweep", "z_um": {"start": -10, "stop": 38, "step": 3}, "outputs": ["sff", "eff"]}
REPROCESS_PER_SWEEP = 2
SAME_ARRAYS = ("depth.tiff", "confidence.tiff", "uncertainty.tiff")
SAME_BYTES = ("all_in_focus.png", "points.ply", "edges.ply")
"""A reprocess's maps equal to the sweep's own bit for bit, these files byte for byte (tests/test_dask_cluster.py's
claim); the other files carry the job's id or time."""


@pytest.fixture(scope="module")
def database(postgres):  # noqa: F811
    url = postgres.database()
    yield url
    postgres.drop(url)


@pytest.fixture(scope="module")
def bucket(s3):  # noqa: F811
    return s3.bucket()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory, s3):  # noqa: F811  (s3: its credentials are in the environment the workers get)
    """The scheduler and two workers, which import the processing (torch and all, ~10 s under load) as they start,
    not at their first task, and join while the instances start (the test waits for them)."""
    cluster = Cluster(tmp_path_factory.mktemp("dask"), {"PYTHONPATH": str(REPO)})
    try:
        for name in ("cpu-0", "cpu-1"):
            cluster.worker(name, "--preload", "service.kinds.offline")
        yield cluster
    finally:
        cluster.stop()


def _config(path: Path, sections: str) -> Path:
    config = write_config(path, "step", 30.0)
    config.write_text(config.read_text() + sections, encoding="utf-8")
    return config


@pytest.fixture(scope="module")
def instances(tmp_path_factory, database, s3, bucket, cluster):  # noqa: F811
    """(head, farm): the head's instance, and a processing-only one for a head of its own that no instance runs
    (``cell-2``: a hardware job submitted to it stays queued)."""
    root = tmp_path_factory.mktemp("instances")
    shared = (f'[storage]\nurl = "s3://{bucket}/plant"\nendpoint_url = "{s3.endpoint_url}"\n'
              f'[processing]\naddress = "{cluster.address}"\n')
    store = f'[jobstore]\nurl = "{database}"\nlease_s = {LEASE_S}\n'
    head = ServerProcess(root / "head-data", _config(
        root / "head.toml", shared + store + 'head = "h1"\ninstance = "head-1"\n'))
    farm = ServerProcess(root / "farm-data", _config(
        root / "farm.toml", shared.replace("[processing]\n", "[processing]\nconcurrency = 2\n") + store +
        'head = "cell-2"\ninstance = "farm-1"\nhardware = false\n'))
    # Started at once (each migrates the shared database under its advisory lock, so either may be first).
    with ThreadPoolExecutor(2) as pool:
        starts = [pool.submit(server.start) for server in (head, farm)]
    try:
        for start in starts:
            start.result()
        yield head, farm
    finally:
        with ThreadPoolExecutor(2) as pool:  # each waits for its queue to stop: at once
            list(pool.map(ServerProcess.stop, (farm, head)))


def test_a_queued_job_cancelled_through_one_instance_ends_the_stream_followed_through_another(instances):
    head, farm = instances
    with Client(farm.url, farm.key) as through_farm, Client(head.url, farm.key) as through_head:
        job = through_farm.submit({"kind": "zsweep", "z_um": [0, 10, 20], "outputs": ["sff"]})  # for cell-2
        followed: list = []
        events: list = []
        follower = threading.Thread(target=lambda: followed.append(through_head.wait(job.id, on_event=events.append)),
                                    daemon=True)
        follower.start()
        # The follower's stream is open (its first event, the queued state, received) before the cancel.
        wait_for(lambda: events, 30, "the stream's first event")
        assert events[0].state == "queued"
        assert through_farm.cancel(job.id).state == "cancelled"
        # Relayed at the head's next heartbeat (every min(LEASE_S / 4, 1 s)); a few for a loaded machine.
        follower.join(10 * LEASE_S)
        assert not follower.is_alive(), "the stream followed through the head's instance did not end"
    [ended] = followed
    assert (ended.state, ended.error) == ("cancelled", "cancelled before it started")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _finished_tasks(cluster: Cluster) -> list[str]:
    """The keys of the tasks a worker finished (the scheduler's recent transitions to memory)."""
    def finished(dask_scheduler) -> list[str]:
        return sorted({str(t[0]) for t in dask_scheduler.transition_log if t[2] == "memory"})
    return cluster.client.run_on_scheduler(finished)


def _rows(database: str, sql: str) -> list[tuple]:
    """The rows of ``sql`` in the shared database, read behind the instances' backs."""
    name, host = database.removeprefix("postgresql://postgres@/").split("?host=")
    with psycopg.connect(host=host, user="postgres", dbname=name) as conn:
        return conn.execute(sql).fetchall()


def test_sweeps_from_the_head_reprocessed_on_the_cluster_survive_a_killed_worker(instances, cluster, database, s3,
                                                                                 bucket):  # noqa: F811
    head, farm = instances
    cluster.client.wait_for_workers(2, timeout=120)
    with Client(head.url, head.key, timeout_s=120) as through_head, \
            Client(farm.url, head.key, timeout_s=120) as through_farm:
        sweeps = [through_head.submit(SWEEP).id for _ in range(2)]
        sweeps = [through_head.wait(job_id) for job_id in sweeps]
        assert [s.state for s in sweeps] == ["succeeded"] * 2, [s.error for s in sweeps]
        # A worker killed at the first progress report of the batch's first processing step, mid-task: the scheduler
        # reruns that task on the other worker (the killed one's nanny starts a new one, at a new address).
        pids = cluster.client.run(os.getpid)
        killed: list[tuple[str, str]] = []

        def kill_first(event: tuple[float, dict]) -> None:
            _, message = event
            if not killed and "process_stack" in message["key"]:
                killed.append((message["worker"], message["key"]))
                os.kill(pids[message["worker"]], signal.SIGKILL)
        cluster.client.subscribe_topic(TOPIC, kill_first)
        # The batch, through both instances alternately; every job's request sent a second time with its key.
        submitted: dict[str, list[str]] = {}
        for n in range(2 * REPROCESS_PER_SWEEP):
            spec = {"kind": "reprocess", "job": sweeps[n % 2].id, "outputs": ["sff", "eff"]}
            for client in (through_head, through_farm)[n % 2], (through_farm, through_head)[n % 2]:
                submitted.setdefault(f"batch-{n}", []).append(client.submit(spec, idempotency_key=f"batch-{n}").id)
        ids = [first for first, again in submitted.values() if first == again]
        assert len(ids) == len(set(ids)) == 2 * REPROCESS_PER_SWEEP  # one job per key
        jobs = [through_head.wait(job_id) for job_id in ids]
        cluster.client.unsubscribe_topic(TOPIC)
        assert [j.state for j in jobs] == ["succeeded"] * len(ids), [(j.id, j.error) for j in jobs]
        [(victim, victim_key)] = killed
        assert any(j.id in victim_key for j in jobs) and victim not in cluster.workers()
        reporters = {m["worker"] for _, m in cluster.client.get_events(TOPIC) if m["key"] == victim_key}
        assert victim in reporters and len(reporters) == 2  # the killed worker's first slice, then the rerun
        # Both instances took jobs of the batch, and jobs ran at once (the two instances, the farm's concurrency).
        owners = dict(_rows(database, "SELECT id, owner FROM jobs WHERE kind = 'reprocess'"))
        assert set(owners) == set(ids) and set(owners.values()) == {"head-1", "farm-1"}, owners
        spans = sorted((j.started_at, j.finished_at) for j in jobs)
        assert any(later[0] < earlier[1] for earlier, later in zip(spans, spans[1:])), spans

        # Nothing duplicated: one processing task per job reached a result (the killed one's rerun included), and
        # each job's result rows are its files, once each; nothing lost: the head's own sweep results, the bucket.
        finished = _finished_tasks(cluster)
        for job in jobs:
            assert len([k for k in finished if f"omm3d-process_stack-{job.id}-" in k]) == 1, job.id
        rows: dict[str, list[str]] = {}
        for job_id, name in _rows(database, "SELECT job_id, name FROM results"):
            rows.setdefault(job_id, []).append(name)
        stored = s3.objects(bucket, "plant/jobs/")
        for job in jobs:
            source = next(s for s in sweeps if s.id == job.spec.job)
            assert sorted(rows[job.id]) == sorted(rows[source.id]), job.id  # the sweep's files, once each
            recorded = {r.name: r.sha256 for r in through_farm.results(job.id).items}
            manifest = json.loads(stored[f"plant/jobs/{job.id}/manifest.json"])["files"]
            ours, theirs = (lambda name, i=i: stored[f"plant/jobs/{i}/results/{name}"] for i in (job.id, source.id))
            for name in recorded:
                assert _sha256(ours(name)) == recorded[name] == manifest[f"results/{name}"]["sha256"], (job.id, name)
            for name in SAME_ARRAYS:
                np.testing.assert_array_equal(tifffile.imread(io.BytesIO(ours(name))),
                                              tifffile.imread(io.BytesIO(theirs(name))), err_msg=f"{job.id} {name}")
            for name in SAME_BYTES:
                assert ours(name) == theirs(name), (job.id, name)
        listed = through_head.jobs(kind="reprocess")
        assert sorted(j.id for j in listed.items) == sorted(ids) and listed.total == len(ids)
