"""The executor seam (service.executor) in this process, its configuration, and an unreachable scheduler; the real
cluster is tests/test_dask_cluster.py's."""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from drivers.config import ConfigError, ProcessingConfig, load_config
from service import executor
from service.acquire import JobCancelled
from tests.dask_support import Job
from tests.test_api_support import free_port


def Queue(processing: ProcessingConfig) -> SimpleNamespace:
    """What :func:`service.executor.runner` reads of a :class:`service.queue.JobQueue`: the configuration."""
    return SimpleNamespace(instrument=SimpleNamespace(config=SimpleNamespace(processing=processing)))


def steps(count: int, scale: float, *, progress) -> float:
    for done in range(1, count + 1):
        progress(done, count)
    return scale * count


def test_in_process_passes_the_progress_and_stops_at_the_next_report_once_cancelled():
    job = Job()
    run = executor.runner(Queue(ProcessingConfig()), job)
    seen: list[tuple] = []
    assert run(steps, 3, 0.5, gpu=True, progress=lambda *values: seen.append(values)) == 1.5
    assert seen == [(1, 3), (2, 3), (3, 3)]

    def cancel_at_two(done: int, count: int) -> None:
        seen.append((done, count))
        if done == 2:
            job.stop.set()

    seen.clear()
    with pytest.raises(JobCancelled, match="^cancelled while processing$"):
        run(steps, 5, 1.0, progress=cancel_at_two)
    assert seen == [(1, 5), (2, 5)]  # the report after the cancel raised instead of reaching the service


def test_a_step_without_progress_gets_its_arguments_only():
    run = executor.runner(Queue(ProcessingConfig()), Job())
    assert run(divmod, 7, 2) == (3, 1)


def test_the_default_is_in_process_and_one_client_serves_each_cluster():
    assert executor.executor_for(ProcessingConfig()) is executor.executor_for(ProcessingConfig())
    assert isinstance(executor.executor_for(ProcessingConfig()), executor.InProcess)
    address = f"tcp://127.0.0.1:{free_port()}"
    try:
        first = executor.executor_for(ProcessingConfig(address=address))
        assert isinstance(first, executor.DaskExecutor) and first.address == address
        assert executor.executor_for(ProcessingConfig(address=address)) is first
        assert executor.executor_for(ProcessingConfig(address=address, gpu="cpu")).gpu_policy == "cpu"
    finally:
        executor.close_all()  # nothing was connected: closing is a no-op
    assert executor.executor_for(ProcessingConfig(address=address)) is not first
    executor.close_all()


def test_an_unreachable_scheduler_fails_the_step_naming_it(monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr(executor, "CONNECT_TIMEOUT_S", 1.0)
    address = f"tcp://127.0.0.1:{free_port()}"  # nothing listens there
    dask = executor.DaskExecutor(ProcessingConfig(address=address))
    started = time.monotonic()
    with pytest.raises(executor.ExecutorError, match=f"^the Dask scheduler at {address} is not reachable: "):
        dask.run(Job(), divmod, (7, 2), {}, gpu=False, progress=None)
    # The connect timeout (1 s) plus distributed's last retry: never a hang.
    assert time.monotonic() - started < 10.0
    dask.close()


def test_a_job_evaluation_without_its_cluster_is_a_503_naming_the_scheduler(tmp_path):
    # The Z-sweep stays in the head's process; the evaluation of its height map goes through the seam, to a
    # scheduler that is not there.
    from service.client import ApiError, Client
    from tests.test_api_support import ServerProcess, write_config

    address = f"tcp://127.0.0.1:{free_port()}"  # nothing listens there
    config = write_config(tmp_path / "head.toml")
    config.write_text(config.read_text() + f'[processing]\naddress = "{address}"\n', encoding="utf-8")
    server = ServerProcess(tmp_path / "data", config).start()
    try:
        with Client(server.url, server.key, timeout_s=60) as client:
            sweep = client.wait(client.submit({"kind": "zsweep", "z_um": [0, 10, 20, 30, 40],
                                               "outputs": ["sff"]}).id)
            assert sweep.state == "succeeded", sweep.error
            step = {"id": "step", "kind": "step_height",
                    "reference": {"shape": "rectangle", "unit": "px", "x": 5, "y": 10, "width": 60, "height": 100},
                    "measure": {"shape": "rectangle", "unit": "px", "x": 95, "y": 10, "width": 60, "height": 100}}
            with pytest.raises(ApiError) as refused:
                client.evaluate_job(sweep.id, [step])
            assert refused.value.status == 503
            assert refused.value.detail.startswith(f"the evaluation could not run: the Dask scheduler at {address} "
                                                   "is not reachable: "), refused.value.detail
            assert client.evaluations(sweep.id) == []  # nothing kept
    finally:
        server.stop()


@pytest.mark.parametrize("section, error", [
    ('address = "http://scheduler:8786"', "processing.address: 'http://scheduler:8786' is not a Dask scheduler "
                                          "address (tcp://host:8786 or tls://host:8786)"),
    ('gpu = "gpu"', "processing.gpu: Input should be 'wait' or 'cpu'"),
    ('adress = "tcp://scheduler:8786"', "processing.adress: Extra inputs are not permitted"),
    ("concurrency = 0", "processing.concurrency: Input should be greater than or equal to 1"),
])
def test_processing_configuration_errors_name_the_key(tmp_path, section, error):
    path = tmp_path / "head.toml"
    path.write_text(f"[processing]\n{section}\n", encoding="utf-8")
    with pytest.raises(ConfigError) as raised:
        load_config(path)
    assert error in str(raised.value)


def test_processing_configuration_defaults_and_a_cluster(tmp_path):
    assert load_config(None).processing == ProcessingConfig(address=None, gpu="wait", concurrency=1)
    path = tmp_path / "head.toml"
    path.write_text('[processing]\naddress = "tls://scheduler:8786"\ngpu = "cpu"\nconcurrency = 4\n',
                    encoding="utf-8")
    assert load_config(path).processing == ProcessingConfig(address="tls://scheduler:8786", gpu="cpu", concurrency=4)
