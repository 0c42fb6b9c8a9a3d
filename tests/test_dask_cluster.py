"""Processing on a real Dask cluster (issue 15): ``dask scheduler`` and two ``dask worker`` processes (with their
nannies) on loopback, and ``omm3d serve`` instances whose ``[processing] address`` names that scheduler.

Through the service: a reprocess on the cluster writes results bit-identical to the in-process processing of the
same raw data (the Z-sweep's own, streamed in the service), and the progress logged by the worker reaches the job's
SSE stream; a program's evaluation and the evaluation of a finished job run on a worker and give this process's
numbers. Through :class:`service.executor.DaskExecutor` with a step of this module that takes its time (the
service's own steps last well under a second on the small test head, and AFVA training, the long one, takes tens of
seconds an epoch on this loaded machine): a cancel ends the step within a second and stops the worker's task at its
next check; a worker killed mid-task is replaced and the task rerun, and once the scheduler's allowed failures are
used up the step fails naming the cause; a GPU step on a cluster without GPU workers runs on a CPU worker
(``gpu = "cpu"``) or waits, saying so and in phase ``waiting_for_gpu``, until a worker with ``--resources GPU=1``
joins (``gpu = "wait"``).
"""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import tifffile

from api_schemas.programs import ProgramDefinition
from drivers.config import ProcessingConfig
from processing.x3p import read_x3p
from service.acquire import JobCancelled
from service.evaluations import evaluate_height_map, square_pixels
from service.executor import TOPIC, WAITING_PHASE, DaskExecutor, ExecutorError
from tests.test_api_support import REPO, ServerProcess, wait_for, write_config

pytest.importorskip("distributed")
from tests.dask_support import Cluster, Job, stop  # noqa: E402  (needs distributed)

ALLOWED_FAILURES = 1
"""The scheduler reruns a task whose worker died once; the second death fails it (KilledWorker)."""
SWEEP = {"kind": "zsweep", "z_um": {"start": -10, "stop": 40, "step": 2}, "outputs": ["sff", "eff"]}
STEP_S = 0.05
"""One step of :func:`slow_steps`: the cancel is seen at the next step (CANCEL_CHECK_S later at most)."""


def _env() -> dict[str, str]:
    # The workers import this module's steps by name, as pytest imports it (tests/ on the path).
    return {"DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": str(ALLOWED_FAILURES),
            "PYTHONPATH": os.pathsep.join([str(REPO / "tests"), str(REPO)])}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    cluster = Cluster(tmp_path_factory.mktemp("dask"), _env())
    try:
        cluster.worker("cpu-0")
        cluster.worker("cpu-1")
        cluster.client.wait_for_workers(2, timeout=120)
        yield cluster
    finally:
        cluster.stop()


@pytest.fixture(scope="module")
def server(tmp_path_factory, cluster):
    config = write_config(tmp_path_factory.mktemp("head") / "head.toml")
    with config.open("a", encoding="utf-8") as handle:
        handle.write(f'[processing]\naddress = "{cluster.address}"\nconcurrency = 2\n')
    proc = ServerProcess(tmp_path_factory.mktemp("data"), config).start()
    yield proc
    proc.stop()


@pytest.fixture(scope="module")
def client(server):
    from service.client import Client

    with Client(server.url, server.key, timeout_s=120) as c:
        yield c


@pytest.fixture(scope="module")
def sweep(client):
    """A Z-sweep processed in the service as it was acquired (in-process, streamed)."""
    job = client.wait(client.submit(SWEEP).id)
    assert job.state == "succeeded", job.error
    return job


def _results(server: ServerProcess, job_id: str) -> Path:
    return server.data_dir / "jobs" / job_id / "results"


def test_reprocess_on_the_cluster_is_bit_identical_to_in_process(server, client, sweep, cluster):
    events = []
    done = client.wait(client.submit({"kind": "reprocess", "job": sweep.id, "outputs": ["sff", "eff"]}).id,
                       on_event=events.append)
    assert done.state == "succeeded", done.error
    # It ran on the cluster: its worker logged the progress of every slice, and that progress reached the SSE.
    logged = [msg for _, msg in cluster.client.get_events(TOPIC) if done.id in msg["key"]]
    assert logged and {m["worker"] for m in logged} <= set(cluster.workers())
    assert [m["values"][1] for m in logged] == list(range(1, 27))  # the sweep's 26 slices
    streamed = [e.progress.done for e in events if e.type == "progress" and e.progress.phase == "processing"]
    assert streamed and set(streamed) <= set(range(1, 27)) and streamed == sorted(streamed)
    here, there = _results(server, sweep.id), _results(server, done.id)
    for name in ("depth.tiff", "confidence.tiff", "uncertainty.tiff"):
        np.testing.assert_array_equal(tifffile.imread(there / name), tifffile.imread(here / name), err_msg=name)
    for name in ("all_in_focus.png", "points.ply", "edges.ply"):
        assert (there / name).read_bytes() == (here / name).read_bytes(), name


def test_two_offline_jobs_of_one_instance_run_at_once_on_two_workers(server, client, sweep, cluster):
    # [processing] concurrency = 2: the instance claims two jobs (each on its own) and each step takes a worker.
    ids = [client.submit({"kind": "reprocess", "job": sweep.id, "outputs": ["sff"]}).id for _ in range(4)]
    jobs = [client.wait(job_id) for job_id in ids]
    assert [job.state for job in jobs] == ["succeeded"] * 4, [job.error for job in jobs]
    spans = sorted((job.started_at, job.finished_at) for job in jobs)
    # With one offline worker thread each job starts after the one before it ended; here some overlap.
    assert any(later[0] < earlier[1] for earlier, later in zip(spans, spans[1:])), spans
    workers = {msg["worker"] for _, msg in cluster.client.get_events(TOPIC) if any(i in msg["key"] for i in ids)}
    assert len(workers) == 2


PROGRAM = {
    "description": "Height of the 30 um step, evaluated on the cluster",
    "acquisition": SWEEP,
    "evaluation": [{"id": "step", "kind": "step_height",
                    "reference": {"shape": "rectangle", "unit": "px", "x": 5, "y": 10, "width": 60, "height": 100},
                    "measure": {"shape": "rectangle", "unit": "px", "x": 95, "y": 10, "width": 60, "height": 100}}],
    "tolerances": {"step.height": {"nominal": 30.0, "lower": 29.0, "upper": 31.0, "unit": "um"}},
}


def _ran_on_cluster(cluster: Cluster, key_part: str) -> list[str]:
    """The keys of the tasks containing ``key_part`` that a worker finished (the scheduler's recent transitions)."""
    def finished(dask_scheduler) -> list[str]:
        return sorted({str(t[0]) for t in dask_scheduler.transition_log if t[2] == "memory"})
    return [key for key in cluster.client.run_on_scheduler(finished) if key_part in key]


def test_a_programs_evaluation_and_a_job_evaluation_run_on_the_cluster(server, client, cluster):
    client.put_program("step-on-cluster", PROGRAM)
    run = client.wait(client.run_program("step-on-cluster", "c-1").id)
    assert run.state == "succeeded", run.error
    assert _ran_on_cluster(cluster, f"omm3d-evaluate_height_map-{run.id}-")  # the measurement stayed on the head
    again = client.evaluate_job(run.id, PROGRAM["evaluation"], tolerances=PROGRAM["tolerances"])
    assert _ran_on_cluster(cluster, f"omm3d-evaluate_height_map-evaluation-{run.id}-")
    # The same numbers as this process's evaluation of the run's files. The run evaluated the map it measured, not
    # the one depth.x3p keeps (metres in float64; the two differed in one run of this module, not in others), so
    # its step is held to the depth map's own precision: float32 eps at 30 um is 1.9e-6 um; 1e-5 um is five of it.
    definition = ProgramDefinition.model_validate(PROGRAM)
    results = _results(server, run.id)
    kept = square_pixels(read_x3p(results / "depth.x3p"), tifffile.imread(results / "uncertainty.tiff").astype(float))
    here = evaluate_height_map(kept, definition.evaluation, definition.tolerances)
    assert [c.model_dump(mode="json") for c in again.characteristics] == here.characteristics
    [measured], [expected] = run.characteristics, here.characteristics
    assert (measured.name, measured.verdict) == (expected["name"], expected["verdict"]) == ("step.height", "ok")
    # The run evaluated its in-memory float32 map, `here` the map read back from depth.x3p: the same heights up to
    # float32 rounding, whose step at 30 um is 3.6e-6 um (eps 1.19e-7 x 30); they differed in one run of the module.
    # 1e-5 um is about three such steps.
    assert abs(measured.value - expected["value"]) < 1e-5, (measured, expected)
    assert again.verdict == run.verdict == here.verdict == "ok"


def slow_steps(count: int, stopped_file: str | None = None, *, progress) -> str:
    """``count`` steps of :data:`STEP_S`, each reported; writes the step it stopped at to ``stopped_file``;
    returns the name of the worker that finished."""
    from distributed import get_worker

    done = 0
    try:
        for done in range(1, count + 1):
            time.sleep(STEP_S)
            progress(done, count)
    finally:
        if stopped_file:
            Path(stopped_file).write_text(str(done))
    return get_worker().name


class Running:
    """:meth:`DaskExecutor.run` of :func:`slow_steps` in a thread, its progress and outcome recorded."""

    def __init__(self, executor: DaskExecutor, job: Job, count: int, *, gpu: bool = False,
                 stopped_file: Path | None = None) -> None:
        self.progress: list[tuple] = []
        self.outcome: object = None
        self.ended = threading.Event()

        def target() -> None:
            try:
                self.outcome = executor.run(job, slow_steps, (count, stopped_file and str(stopped_file)), {},
                                            gpu=gpu, progress=lambda *values: self.progress.append(values))
            except Exception as exc:  # the outcome under test
                self.outcome = exc
            self.ended.set()

        threading.Thread(target=target, daemon=True).start()

    def result(self, timeout_s: float):
        assert self.ended.wait(timeout_s), f"the step did not end within {timeout_s} s"
        return self.outcome


@pytest.fixture()
def executor(cluster):
    executor = DaskExecutor(ProcessingConfig(address=cluster.address, gpu="cpu"))
    yield executor
    executor.close()
    cluster.client.wait_for_workers(2, timeout=120)  # a killed worker's nanny starts a new process


def _kill(cluster: Cluster, worker: str) -> None:
    os.kill(cluster.client.run(os.getpid, workers=[worker])[worker], signal.SIGKILL)


def test_cancel_ends_the_step_within_a_second_and_stops_the_workers_task(cluster, executor, tmp_path):
    job, stopped = Job("j_cancel"), tmp_path / "stopped"
    running = Running(executor, job, 2000, stopped_file=stopped)  # 100 s unless stopped
    wait_for(lambda: len(running.progress) >= 5, 60, "progress from the worker")
    asked = time.monotonic()
    job.stop.set()
    outcome = running.result(5)
    assert isinstance(outcome, JobCancelled) and str(outcome) == "cancelled while processing"
    # Within a second: the service looks every POLL_S, the task at its next step (STEP_S, CANCEL_CHECK_S).
    assert time.monotonic() - asked < 1.0
    # Cooperatively: the worker's task raised at its next step, it was not left running.
    wait_for(stopped.exists, 1, "the worker's task to stop")
    assert int(stopped.read_text()) < 2000 and not cluster.running("j_cancel")


def test_a_killed_worker_is_replaced_and_the_step_rerun(cluster, executor):
    job = Job("j_killed")
    running = Running(executor, job, 60)  # 3 s
    first = wait_for(lambda: running.progress and cluster.running(job.id), 60, "the step on a worker")[0]
    _kill(cluster, first)
    assert running.result(120) in {"cpu-0", "cpu-1"}  # the killed one's nanny restarts it under its name
    assert first not in cluster.workers()
    # Progress came from both: the killed worker's first steps, then the whole rerun on the other.
    assert running.progress.count((1, 60)) == 2 and running.progress[-1] == (60, 60)


def test_a_step_whose_workers_keep_dying_fails_naming_the_cause(cluster, executor):
    job = Job("j_dying")
    running = Running(executor, job, 600)  # 30 s
    killed: list[str] = []
    while not running.ended.is_set() and len(killed) <= ALLOWED_FAILURES:
        workers = cluster.running(job.id)
        if workers and workers[0] not in killed:
            _kill(cluster, workers[0])
            killed.append(workers[0])
        time.sleep(0.05)
    outcome = running.result(60)
    assert isinstance(outcome, ExecutorError), outcome
    assert str(outcome).startswith("the Dask workers running it died (the scheduler gave up after its allowed "
                                   "failures: "), str(outcome)


def test_a_gpu_step_runs_on_a_cpu_worker_when_so_configured(cluster, executor):
    job = Job("j_gpu_cpu")
    assert Running(executor, job, 2, gpu=True).result(60) in {"cpu-0", "cpu-1"}
    assert job.warnings == [f"no worker of the Dask cluster at {cluster.address} offers a GPU (resources GPU=1): "
                            'this GPU step runs on a CPU worker ([processing] gpu = "cpu")']


def test_a_gpu_step_waits_for_a_gpu_worker_saying_so(cluster):
    executor = DaskExecutor(ProcessingConfig(address=cluster.address, gpu="wait"))
    gpu_worker = None
    try:
        job = Job("j_gpu_wait_1")
        waiting = Running(executor, job, 2, gpu=True)
        wait_for(lambda: job.warnings, 30, "the waiting step's warning")
        assert job.warnings == [f"waiting for a worker with a GPU (resources GPU=1) at {cluster.address}: none is "
                                "connected; the job's phase is waiting_for_gpu until one joins or the job is "
                                'cancelled ([processing] gpu = "wait")']
        time.sleep(1.0)  # two CPU workers idle: still waiting, for more than one look at the workers (GPU_LOOK_S)
        assert not waiting.ended.is_set() and waiting.progress == [] and job.phases == [WAITING_PHASE]
        asked = time.monotonic()
        job.stop.set()
        assert isinstance(waiting.result(5), JobCancelled) and time.monotonic() - asked < 1.0
        assert job.phases == [WAITING_PHASE]  # it ended waiting

        job = Job("j_gpu_wait_2")
        waiting = Running(executor, job, 60, gpu=True)  # 3 s once it runs
        wait_for(lambda: job.warnings, 30, "the waiting step's warning")
        gpu_worker = cluster.worker("gpu-0", "--resources", "GPU=1")
        # The phase goes back to processing as the worker joins (seen within GPU_LOOK_S), while the step runs.
        wait_for(lambda: len(job.phases) == 2, 120, "the phase to leave waiting_for_gpu")
        assert job.phases == [WAITING_PHASE, "processing"] and not waiting.ended.is_set()
        assert waiting.result(120) == "gpu-0" and job.phases == [WAITING_PHASE, "processing"]
        assert waiting.progress[-1] == (60, 60)
    finally:
        executor.close()
        if gpu_worker is not None:
            stop([gpu_worker])


def test_a_closed_client_is_replaced_at_the_next_step(cluster, executor):
    # A client that gave up on a lost scheduler is closed; the next job must connect anew, not wait on it.
    executor.client().close()
    assert Running(executor, Job("j_reconnect"), 1).result(60) in {"cpu-0", "cpu-1"}
    assert executor.client().status == "running"


def test_the_compose_file_starts_workers_as_the_tests_do():
    """deploy/compose.yaml is not run here (no container engine); its workers are held to what the cluster tests
    run: the Dask configuration that unsets Dask's MALLOC_TRIM_THRESHOLD_, one thread, and the processing preloaded
    as the end-to-end test's workers have it (tests/test_scaleout_e2e.py)."""
    import yaml

    compose = yaml.safe_load((REPO / "deploy" / "compose.yaml").read_text(encoding="utf-8"))
    services = compose["services"]
    assert {"db", "objects", "scheduler", "worker-cpu", "worker-gpu", "head", "farm"} <= set(services)
    for name in ("worker-cpu", "worker-gpu"):
        worker = services[name]
        command = worker["command"]
        assert worker["entrypoint"] == ["dask"] and command[:2] == ["worker", "tls://scheduler:8786"], name
        assert command[command.index("--nthreads") + 1] == "1", name
        assert command[command.index("--preload") + 1] == "service.kinds.offline", name
        assert worker["environment"]["DASK_CONFIG"] == "/etc/dask" and "./dask:/etc/dask:ro" in worker["volumes"]
    assert "--resources" in services["worker-gpu"]["command"] and "--resources" not in services["worker-cpu"][
        "command"]
    assert "8786" not in str(services["scheduler"].get("ports", ""))  # never an open scheduler
