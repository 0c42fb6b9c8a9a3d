"""The one seam through which a job's processing step runs: in the service's own process (the default) or on a
Dask ``distributed`` cluster (``[processing] address = "tls://scheduler:8786"``).

A kind calls ``run = runner(queue, context)`` once and then ``run(fn, *args, gpu=..., progress=..., **kwargs)``
for each processing step: ``fn`` is a module-level function of omm3d (a worker imports it by name) whose
arguments and result pickle. A step an API request makes outside any job (a finished job's evaluation) takes its
``run`` from ``request_runner(config, label)``. ``progress`` is the service-side callback of the step; ``fn`` receives in its place a
callable with the same arguments that reports to it (in this process: directly; on a worker: through the
scheduler's events, :meth:`distributed.Worker.log_event`) and raises :class:`service.acquire.JobCancelled` once the
job is to stop, so a step stops between its slices, planes or epochs. On a cluster the cancellation travels as a
:class:`distributed.Event`; a task that does not stop within :data:`CANCEL_GRACE_S` is released and the job ends
cancelled regardless.

``gpu=True`` tags the task ``resources={"GPU": 1}``: only workers started with ``--resources GPU=1`` take it. When
none is connected, ``[processing] gpu`` decides: ``"wait"`` (the job warns that it waits, and its phase is
:data:`WAITING_PHASE` until such a worker joins or the job is cancelled) or ``"cpu"`` (the task runs untagged on any
worker, with a warning). A worker that dies mid-task is replaced by the scheduler, which reruns the task on another
worker up to its ``distributed.scheduler.allowed-failures`` times (3 by default); then the step fails with
:class:`ExecutorError`, naming the cause, and so does a scheduler that cannot be reached.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Protocol

import numpy as np

from drivers.config import ProcessingConfig
from service.acquire import JobCancelled

if TYPE_CHECKING:
    from service.queue import JobContext, JobQueue

log = logging.getLogger("omm3d.executor")

TOPIC = "omm3d-progress"
"""The scheduler's event topic on which workers report the progress of omm3d tasks."""
GPU = {"GPU": 1}
CONNECT_TIMEOUT_S = 10.0
POLL_S = 0.1
"""How often the service looks at a waiting job's cancellation (the cancel then needs one worker check)."""
CANCEL_CHECK_S = 0.1
"""Shortest interval between two looks of a worker's task at the job's cancellation (one scheduler round trip)."""
CANCEL_GRACE_S = 0.5
"""How long a cancelled task may take to reach its next check before it is released (the job ends within 1 s)."""
LOST_SCHEDULER_S = 30.0
"""How long the service waits for a lost scheduler connection to come back before the step fails."""
WAITING_PHASE = "waiting_for_gpu"
"""The job's phase while its GPU step waits for a worker with a GPU; ``processing`` again once one is connected."""
GPU_LOOK_S = 0.5
"""How often a waiting GPU step asks the scheduler whether a worker with a GPU has joined."""


class ExecutorError(ValueError):
    """The cluster could not run a step: the scheduler is unreachable, or workers died running it more often than
    the scheduler allows. A ``ValueError``, so each kind reports it as its processing failure."""


class Run(Protocol):
    def __call__(self, fn: Callable[..., Any], /, *args: Any, gpu: bool = False,
                 progress: Callable[..., None] | None = None, **kwargs: Any) -> Any: ...


class InProcess:
    """Runs each step in the calling thread, as the service always has."""

    address = None

    def run(self, context: "JobContext", fn: Callable[..., Any], args: tuple, kwargs: dict, *, gpu: bool,
            progress: Callable[..., None] | None) -> Any:
        # The processing functions choose CUDA themselves when this machine has it (device "auto").
        if progress is not None:
            def checked(*values: Any) -> None:
                if context.cancelled():
                    raise JobCancelled("cancelled while processing")
                progress(*values)
            kwargs = {**kwargs, "progress": checked}
        return fn(*args, **kwargs)

    def close(self) -> None:
        """Nothing to release."""


@dataclass
class WorkerProgress:
    """The ``progress`` that a task on a Dask worker calls: reports to the service under the task's key and raises
    :class:`JobCancelled` once the job's cancellation event is set (looked at every :data:`CANCEL_CHECK_S`)."""

    key: str
    cancel_event: str
    _checked_at: float = field(default=0.0, repr=False)

    def __call__(self, *values: Any) -> None:
        from distributed import Event, get_worker

        now = time.monotonic()
        if now - self._checked_at >= CANCEL_CHECK_S:
            self._checked_at = now
            if Event(self.cancel_event).is_set():
                raise JobCancelled("cancelled while processing")
        # Events travel as msgpack: numpy scalars as Python numbers.
        plain = [v.item() if isinstance(v, np.generic) else v for v in values]
        worker = get_worker()
        worker.log_event(TOPIC, {"key": self.key, "worker": worker.address, "values": plain})


class DaskExecutor:
    """Runs each step as one task on the Dask cluster at ``config.address`` (connected at the first step)."""

    def __init__(self, config: ProcessingConfig) -> None:
        self.address = config.address
        self.gpu_policy = config.gpu
        self._client = None
        self._lock = threading.Lock()
        self._listeners: dict[str, Callable[..., None]] = {}

    def client(self):
        """The connected :class:`distributed.Client`; :class:`ExecutorError` when the scheduler is unreachable."""
        from distributed import Client

        with self._lock:
            if self._client is not None and self._client.status in ("closing", "closed"):
                self._client = None  # it gave up on a lost scheduler: connect anew
            if self._client is None:
                try:
                    client = Client(self.address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
                except OSError as exc:
                    raise ExecutorError(f"the Dask scheduler at {self.address} is not reachable: {exc}") from None
                client.subscribe_topic(TOPIC, self._on_event)
                self._client = client
            return self._client

    def _on_event(self, event: tuple[float, dict]) -> None:
        _, message = event
        listener = self._listeners.get(message.get("key"))
        if listener is None:
            return  # a step that has ended (or another service's)
        try:
            listener(*message["values"])
        except JobCancelled:
            pass  # the service-side callback saw the cancel; the worker learns it from the event
        except Exception:  # a failing report must not stop the client's event loop
            log.exception("progress of %s", message.get("key"))

    def gpu_workers(self) -> list[str]:
        """The addresses of the connected workers that offer a GPU."""
        workers = self.client().scheduler_info(n_workers=-1)["workers"]
        return [address for address, info in workers.items() if info.get("resources", {}).get("GPU", 0) >= 1]

    def run(self, context: "JobContext", fn: Callable[..., Any], args: tuple, kwargs: dict, *, gpu: bool,
            progress: Callable[..., None] | None) -> Any:
        from distributed import Event

        client = self.client()
        key = f"omm3d-{fn.__name__}-{context.id}-{uuid.uuid4().hex[:8]}"
        cancel = Event(f"{key}-cancel", client=client)
        if progress is not None:
            self._listeners[key] = progress
            kwargs = {**kwargs, "progress": WorkerProgress(key, cancel.name)}
        resources, waiting = self._resources(context, gpu)
        future = client.submit(fn, *args, key=key, resources=resources, pure=False, **kwargs)
        try:
            return self._result(client, future, context, cancel, waiting)
        finally:
            self._listeners.pop(key, None)
            future.release()
            if client.status == "running":
                cancel.clear()  # the scheduler forgets a cleared event nobody waits on

    def _resources(self, context: "JobContext", gpu: bool) -> tuple[dict | None, bool]:
        """The task's resources, and whether it waits for a GPU worker (the job then in :data:`WAITING_PHASE`)."""
        if not gpu:
            return None, False
        if self.gpu_workers():
            return GPU, False
        if self.gpu_policy == "cpu":
            context.warn(f"no worker of the Dask cluster at {self.address} offers a GPU (resources GPU=1): this GPU "
                         "step runs on a CPU worker ([processing] gpu = \"cpu\")")
            return None, False
        context.warn(f"waiting for a worker with a GPU (resources GPU=1) at {self.address}: none is connected; the "
                     f"job's phase is {WAITING_PHASE} until one joins or the job is cancelled "
                     "([processing] gpu = \"wait\")")
        context.set_phase(WAITING_PHASE)
        return GPU, True

    def _result(self, client, future, context: "JobContext", cancel, waiting: bool) -> Any:
        from distributed import KilledWorker

        # Waited for here, not with future.result(timeout=...): under load that timeout can end in distributed's
        # sync() with neither result nor error (a CancelledError it does not catch), an UnboundLocalError.
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        lost_since: float | None = None
        looked_at = time.monotonic()
        while not done.wait(POLL_S):
            if waiting and time.monotonic() - looked_at >= GPU_LOOK_S:
                looked_at = time.monotonic()
                if client.status == "running" and self.gpu_workers():
                    waiting = False
                    context.set_phase("processing")  # the scheduler hands the task to the worker that joined
            if context.cancelled():
                cancel.set()
                if done.wait(CANCEL_GRACE_S):
                    break
                future.cancel()
                raise JobCancelled("cancelled while processing")
            if client.status == "running":
                lost_since = None
            elif lost_since is None:
                lost_since = time.monotonic()
            elif time.monotonic() - lost_since > LOST_SCHEDULER_S:
                future.cancel()
                raise ExecutorError(f"the connection to the Dask scheduler at {self.address} was lost for "
                                    f"{LOST_SCHEDULER_S:g} s")
        if waiting:  # it ended before the next look
            context.set_phase("processing")
        if future.status in ("cancelled", "lost"):  # the scheduler forgot it (connection lost)
            raise ExecutorError(f"the Dask scheduler at {self.address} lost the task")
        try:
            return future.result()
        except KilledWorker as exc:
            raise ExecutorError(f"the Dask workers running it died (the scheduler gave up after its allowed "
                                f"failures: {exc})") from None

    def close(self) -> None:
        with self._lock:
            if self._client is not None:
                self._client.close()
                self._client = None


Executor = InProcess | DaskExecutor

_IN_PROCESS = InProcess()
_executors: dict[tuple[str, str], DaskExecutor] = {}
_executors_lock = threading.Lock()


def executor_for(config: ProcessingConfig) -> Executor:
    """The executor of ``config``: in this process without an address, else the one client of that cluster
    (shared by the jobs of every service in this process that names it with the same GPU policy)."""
    if config.address is None:
        return _IN_PROCESS
    with _executors_lock:
        key = (config.address, config.gpu)
        if key not in _executors:
            _executors[key] = DaskExecutor(config)
        return _executors[key]


def close_all() -> None:
    """Disconnect from every cluster (the service's shutdown)."""
    with _executors_lock:
        executors = list(_executors.values())
        _executors.clear()
    for executor in executors:
        executor.close()


def runner(queue: "JobQueue", context: "JobContext") -> Run:
    """The ``run`` of ``context``'s job on its instrument's ``[processing]`` executor."""
    return _bound(executor_for(queue.instrument.config.processing), context)


class Request:
    """What the seam reads of a job, for a step that an API request runs outside any job (a finished job's
    evaluation): the request waits for it, nobody cancels it, and it has no GPU step to wait for."""

    def __init__(self, label: str) -> None:
        self.id = label

    def cancelled(self) -> bool:
        return False

    def warn(self, message: str) -> None:
        log.warning("%s: %s", self.id, message)

    def set_phase(self, phase: str) -> None:
        """A request has no phase."""


def request_runner(config: ProcessingConfig, label: str) -> Run:
    """The ``run`` of a request's step named ``label`` (part of its task key) on ``config``'s executor."""
    return _bound(executor_for(config), Request(label))


def _bound(executor: Executor, context: "JobContext | Request") -> Run:
    def run(fn: Callable[..., Any], /, *args: Any, gpu: bool = False, progress: Callable[..., None] | None = None,
            **kwargs: Any) -> Any:
        return executor.run(context, fn, args, kwargs, gpu=gpu, progress=progress)

    return run
