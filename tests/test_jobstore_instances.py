"""Several service instances on one PostgreSQL job store (a real server, tests/postgres_support.py): a head instance
and a processing-only one share the queue; each job runs exactly once, none is lost, hardware jobs run only on the
instance that owns their head, and a crashed instance's running job is marked interrupted by another."""

from __future__ import annotations

import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import tifffile

from drivers.config import load_config
from drivers.instrument import Instrument
from service.client import Client
from service.events import EventBus
from service.files import DataDir
from service.queue import HeadInUse, JobQueue
from service.store import Store, UploadRecord
from tests.postgres_support import postgres  # noqa: F401 (the session's server, a fixture)
from tests.test_api_support import ServerProcess, wait_for, write_config

SAMPLE = Path(__file__).resolve().parents[1] / "docs" / "samples" / "step-30um.tiff"
SAMPLE_Z_UM = [-10 + 5 * i for i in range(11)]  # docs/samples/make_samples.py's heights
LEASE_S = 1.0
STEP = [{"id": "step", "kind": "step_height",  # the small head's 30 um step: base left, top right
         "reference": {"shape": "rectangle", "unit": "px", "x": 5, "y": 10, "width": 60, "height": 100},
         "measure": {"shape": "rectangle", "unit": "px", "x": 95, "y": 10, "width": 60, "height": 100}}]


class RecordingBus(EventBus):
    """The real bus, keeping every event it carried and the thread that published it: a worker publishes the
    ``running`` state of each job it claims once; the heartbeat relays other instances' jobs."""

    def __init__(self) -> None:
        super().__init__()
        self.events: list[tuple[str, dict]] = []
        self.threads: list[str] = []

    def publish(self, job_id: str, event: dict) -> None:
        self.events.append((job_id, event))
        self.threads.append(threading.current_thread().name)
        super().publish(job_id, event)

    def claims(self) -> list[str]:
        return [job_id for (job_id, event), thread in zip(self.events, self.threads)
                if event["type"] == "state" and event["state"] == "running" and thread != "omm3d-heartbeat"]

    def states(self) -> set[tuple[str, str]]:
        return {(job_id, event["state"]) for job_id, event in self.events if event["type"] == "state"}


class Instance:
    """One service instance as ``create_app`` builds it: its store on the shared database, an instrument, a queue."""

    def __init__(self, root: Path, url: str, name: str, lanes: tuple[str, ...]) -> None:
        self.store = Store(root / name, url, head="h1", instance=name)
        self.instrument = Instrument.from_config(load_config(write_config(root / f"{name}.toml", "step", 30.0)))
        self.bus = RecordingBus()
        # One data directory for both: within one machine the raw data is shared; across machines it is the raw
        # store's part (issue 15), not the job store's.
        self.queue = JobQueue(self.store, DataDir(root / "data"), self.instrument, self.bus, lanes=lanes,
                              lease_s=LEASE_S)

    def start(self) -> "Instance":
        self.instrument.open()
        self.queue.start()
        return self

    def stop(self) -> None:
        self.queue.stop()
        self.instrument.close()
        self.store.close()


@pytest.fixture()
def shared(postgres, tmp_path):  # noqa: F811 (the fixture imported above)
    url = postgres.database()
    instances: list[Instance] = []

    def make(name: str, lanes: tuple[str, ...]) -> Instance:
        instances.append(Instance(tmp_path, url, name, lanes))
        return instances[-1]
    yield make, url
    for instance in instances:
        instance.stop()
    postgres.drop(url)


def _upload(store: Store, data: DataDir) -> str:
    stack = tifffile.imread(SAMPLE)
    record = UploadRecord(id="u_0123456789ab", filename=SAMPLE.name, format="tiff", size_bytes=SAMPLE.stat().st_size,
                          sha256="", shape=list(stack.shape), dtype=str(stack.dtype), created_at=time.time())
    data.upload(record.id).mkdir(parents=True)
    shutil.copy(SAMPLE, data.upload_stack(record.id, "tiff"))
    store.add_upload(record)
    return record.id


def test_two_instances_share_one_queue(shared, tmp_path):
    make, url = shared
    head = make("head-1", ("hardware", "offline")).start()
    farm = make("farm-1", ("offline",)).start()
    upload = _upload(head.store, DataDir(tmp_path / "data"))
    process = {"kind": "process", "upload": upload, "z_um": SAMPLE_Z_UM, "px_um": 0.69, "outputs": ["sff"]}
    sweep = {"kind": "zsweep", "z_um": [0, 10, 20, 30], "outputs": ["sff"]}

    def submit(n: int) -> tuple[str, bool]:
        # Through either instance: 20 processing jobs whose idempotency key is sent to both instances at once (one
        # job each), 20 more without a key, and 10 Z-sweeps for head h1.
        store = (head, farm)[n % 2].store
        if n < 40:
            job, created = store.create_job("process", process, lane="offline", idempotency=("k", f"r{n // 2}", "h"))
        elif n < 60:
            job, created = store.create_job("process", process, lane="offline")
        else:
            job, created = store.create_job("zsweep", sweep, lane="hardware")
        for instance in (head, farm):
            instance.queue.wake()
        return job.id, created

    with ThreadPoolExecutor(8) as pool:
        submitted = list(pool.map(submit, range(70)))
    ids = {job_id for job_id, _ in submitted}
    assert len(ids) == 50 and sum(created for _, created in submitted) == 50
    wait_for(lambda: all(head.store.job(i).state not in ("queued", "running") for i in ids), 240,
             "the 50 jobs to finish")
    jobs = [head.store.job(i) for i in ids]
    assert {j.state for j in jobs} == {"succeeded"}, [(j.id, j.state, j.error) for j in jobs if j.error]
    claims = head.bus.claims() + farm.bus.claims()
    assert sorted(claims) == sorted(ids)  # each claimed once, by one instance
    sweeps = [j for j in jobs if j.kind == "zsweep"]
    assert len(sweeps) == 10 and {j.owner for j in sweeps} == {"head-1"} and {j.head for j in sweeps} == {"h1"}
    # Both instances took processing jobs (the farm the bulk of them while the head was sweeping).
    assert {j.owner for j in jobs if j.kind == "process"} == {"head-1", "farm-1"}
    # An event stream opened on the farm follows the head's sweeps: their final states reach the farm's bus.
    wait_for(lambda: {(j.id, "succeeded") for j in sweeps} <= farm.bus.states(), 10 * LEASE_S,
             "the farm to relay the head's sweeps")


def test_a_crashed_instances_job_is_interrupted_by_another(shared):
    make, url = shared
    farm = make("farm-1", ("offline",)).start()
    # The crashed instance ran a hardware job of its own head, which the processing-only farm never takes itself.
    crashed = Store(farm.store.data_dir, url, head="h9", instance="crashed-1")
    job, _ = crashed.create_job("zsweep", {"kind": "zsweep", "z_um": [0, 10, 20]}, lane="hardware")
    assert crashed.claim_next(lane="hardware", head="h9", lease_s=LEASE_S).owner == "crashed-1"
    crashed.close()  # and never renews the lease
    # Noticed at the first heartbeat (every LEASE_S / 4) after the lease ran out; 10 leases for a loaded machine.
    wait_for(lambda: farm.store.job(job.id).state == "interrupted", 10 * LEASE_S, "the farm to notice the crash")
    record = farm.store.job(job.id)
    assert record.error == ("the service instance crashed-1 running the job stopped renewing its lease; raw data "
                            "gathered so far is kept")
    assert (job.id, "interrupted") in [(i, e["state"]) for i, e in farm.bus.events]


def test_one_instance_per_head_and_cancel_through_another(shared):
    make, url = shared
    head = make("head-1", ("hardware", "offline")).start()
    with pytest.raises(HeadInUse, match="jobstore.head: head 'h1' is run by instance 'head-1'"):
        make("head-2", ("hardware", "offline")).queue.start()
    farm = make("farm-1", ("offline",)).start()
    long = {"kind": "zsweep", "z_um": {"start": 0, "stop": 400, "step": 1}, "outputs": ["sff"]}
    job, _ = farm.store.create_job("zsweep", long, lane="hardware")
    head.queue.wake()
    wait_for(lambda: head.store.job(job.id).done >= 2, 30, "the sweep to acquire")
    wait_for(lambda: any(i == job.id and e["type"] == "progress" for i, e in farm.bus.events), 10 * LEASE_S,
             "the farm to relay the sweep's progress")
    assert farm.queue.cancel(job.id).state == "running"  # asked; the head's heartbeat passes it on
    wait_for(lambda: head.store.job(job.id).state == "cancelled", 10, "the head to cancel the sweep")
    assert head.store.job(job.id).owner == "head-1"
    wait_for(lambda: (job.id, "cancelled") in farm.bus.states(), 10 * LEASE_S, "the farm to relay the cancel")
    progress = [e["progress"]["done"] for i, e in farm.bus.events if i == job.id and e["type"] == "progress"]
    assert progress and progress == sorted(progress)  # the sweep's progress, relayed in order


def test_two_servers_on_one_database_serve_each_others_jobs(postgres, tmp_path):  # noqa: F811
    # Two real `omm3d serve` processes, as deployed: the head's and a processing-only one, each with its own data
    # directory; a key printed by one is valid on the other, and a sweep submitted to the farm runs on the head and
    # is followed to its end through the farm's event stream. Its height map evaluated again through the head (the
    # instance with its results; the farm would need the object store) is listed through the farm.
    url = postgres.database()
    jobstore = f'[jobstore]\nurl = "{url}"\nhead = "h1"\nlease_s = {LEASE_S}\n'
    head_config = write_config(tmp_path / "head.toml", "step", 30.0)
    head_config.write_text(head_config.read_text() + jobstore + 'instance = "head-1"\n')
    farm_config = write_config(tmp_path / "farm.toml", "step", 30.0)
    farm_config.write_text(farm_config.read_text() + jobstore + 'instance = "farm-1"\nhardware = false\n')
    head = ServerProcess(tmp_path / "head-data", head_config).start()
    try:
        farm = ServerProcess(tmp_path / "farm-data", farm_config).start()
        try:
            with Client(farm.url, head.key) as through_farm:
                job = through_farm.submit({"kind": "zsweep", "z_um": [0, 10, 20, 30], "outputs": ["sff"]})
                assert through_farm.wait(job.id).state == "succeeded"  # the farm's stream relayed the head's end
                assert "depth.tiff" in {r.name for r in through_farm.results(job.id).items}
            assert not (tmp_path / "farm-data" / "jobs" / job.id).exists()  # it ran on the head
            assert (tmp_path / "head-data" / "jobs" / job.id / "results" / "depth.tiff").exists()
            with Client(head.url, farm.key) as through_head:  # each start rotated its own key only
                assert through_head.job(job.id).state == "succeeded"
                saved = [through_head.evaluate_job(job.id, STEP, note=f"try {n}") for n in (1, 2)]
            assert [e.id for e in saved] == [1, 2]
            with Client(farm.url, head.key) as through_farm:
                assert through_farm.evaluations(job.id) == saved
                with farm.http(head.key) as http:
                    assert http.get(f"/api/v1/jobs/{job.id}/evaluations/2").json() == saved[1].model_dump(mode="json")
        finally:
            farm.stop()
    finally:
        head.stop()
        postgres.drop(url)


def test_an_instance_stops_a_job_another_has_marked_interrupted(shared):
    # What an instance cut off from the database for longer than its lease finds when it is back: another instance
    # has marked its job interrupted. Its heartbeat sees the job is no longer its own and stops it, and the job
    # keeps the outcome the other instance recorded; the head is free for the next sweep.
    make, url = shared
    head = make("head-1", ("hardware",)).start()
    long, _ = head.store.create_job("zsweep", {"kind": "zsweep", "z_um": {"start": 0, "stop": 400, "step": 1},
                                               "outputs": ["sff"]}, lane="hardware")
    head.queue.wake()
    wait_for(lambda: head.store.job(long.id).done >= 2, 30, "the sweep to acquire")
    other = Store(head.store.data_dir, url, instance="farm-1")
    other.finish(long.id, "interrupted", "the service instance head-1 running the job stopped renewing its lease")
    other.close()
    short, _ = head.store.create_job("zsweep", {"kind": "zsweep", "z_um": [0, 10, 20], "outputs": ["sff"]},
                                     lane="hardware")
    head.queue.wake()
    wait_for(lambda: head.store.job(short.id).state == "succeeded", 60, "the next sweep to run")
    record = head.store.job(long.id)
    assert record.state == "interrupted" and record.error.startswith("the service instance head-1")
    assert record.done < 401  # stopped, not acquired to its end
