"""The persistent job queue and its workers.

Worker threads take jobs from the store in submission order, each from its *lane*: the *hardware* worker runs
the jobs that need the instrument (one at a time: it holds :meth:`Instrument.session` while acquiring), the
*offline* workers (``[processing] concurrency``, one by default) the jobs that only process stored data. What a
job does is its kind's (:mod:`service.kinds`).

Several service instances may share one store (PostgreSQL): each runs the hardware jobs of the head it owns (one
instance per head, :meth:`Store.claim_head`) and, if configured, offline jobs of any head. A heartbeat thread
renews the leases of the jobs this instance runs, passes on cancel requests made through other instances, and
marks interrupted the running jobs of instances whose leases expired.

State changes and progress go to the store (so they survive a restart) and to the event bus (for SSE).
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
from typing import Callable, Iterable

from pydantic import TypeAdapter

from api_schemas import JobSpec
from drivers.config import JobStoreConfig
from drivers.instrument import Instrument
from service import storage
from service.acquire import JobCancelled
from service.calibrations import MlaCalibrations
from service.diskspace import disk_full_message, is_disk_full, release_reserve
from service.events import EventBus
from service.files import DataDir
from service.kinds import KINDS, LANES
from service.kinds.common import ACQUISITION_SHARE
from service.pipeline import HeightMap, ProgressCallback
from service.store import DEFAULT_LEASE_S, JobRecord, ResultRecord, Store

log = logging.getLogger("omm3d.queue")
SPEC = TypeAdapter(JobSpec)
HEARTBEAT_MAX_S = 1.0
"""The longest pause between heartbeats: also how late a cancel made through another instance arrives, and how
late another instance's job events reach this one's event streams."""
RELAY_WINDOW_S = 10.0
"""How far back the relay looks for jobs finished on other instances: their clocks may be that much behind."""


class HeadInUse(RuntimeError):
    """Another live instance runs this head's hardware jobs."""


class JobContext:
    """What a running job reports through: progress, warnings, the final state, and whether to stop."""

    def __init__(self, job_queue: "JobQueue", job: JobRecord) -> None:
        self.id = job.id
        self.job = job
        self._queue = job_queue
        self.cancel_requested = threading.Event()
        self._published = False
        self.evaluate: Callable[[HeightMap | None], list[ResultRecord]] | None = None
        """Set by a kind that evaluates what another kind measured (a program): called with the height map
        before the job succeeds, returns the files it wrote; its ``ValueError`` fails the job."""

    def cancelled(self) -> bool:
        return self.cancel_requested.is_set() or self._queue.stopping

    def progress(self, phase: str, done: int, total: int, fraction: float, eta_s: float | None = None) -> None:
        self._queue.store.set_progress(self.id, phase, done, total, min(1.0, fraction), eta_s)
        self._queue.publish(self.id, "progress")

    def set_phase(self, phase: str) -> None:
        """Say what the job does now without changing its counts (a GPU step waiting for a cluster worker)."""
        self._queue.store.set_phase(self.id, phase)
        self._queue.publish(self.id, "progress")

    def processing_progress(self, total: int) -> ProgressCallback:
        """The callback of a long processing step (AFVA training): reports it after the acquisition's share, with
        the step's time estimate, and stops it with :class:`JobCancelled` when the job is to stop."""
        def report(fraction: float, eta_s: float) -> None:
            if self.cancelled():
                raise JobCancelled("cancelled while processing")
            self.progress("processing", total, total, ACQUISITION_SHARE + (1 - ACQUISITION_SHARE) * fraction,
                          eta_s)
        return report

    def warn(self, message: str) -> None:
        log.warning("job %s: %s", self.id, message)
        self._queue.store.add_warning(self.id, message)
        self._queue.publish(self.id, "warning", message)

    def succeed(self, results: list[ResultRecord], height_map: HeightMap | None = None) -> None:
        """List the result files and end the job ``succeeded`` (after :attr:`evaluate`, when set; a failed
        evaluation fails the job, the measurement's files still listed)."""
        error = None
        if self.evaluate is not None:
            try:
                results = [*results, *self.evaluate(height_map)]
            except ValueError as exc:
                error = f"evaluation failed: {exc}"
        stored = self._publish()  # before the results are listed: no instance lists what the store has not got
        if stored is not None:
            self.finish("failed", stored)
            return
        for result in results:
            self._queue.store.add_result(result)
        self.finish("succeeded" if error is None else "failed", error)

    def _publish(self) -> str | None:
        """The job's files to the ``[storage]`` object store, once (:func:`service.storage.publish_job`): the
        failure, saying that the data directory keeps them, or ``None``."""
        if self._published:
            return None
        self._published = True
        failed = storage.publish_job(self._queue.data, self.id)
        return None if failed is None else f"{failed}; raw data and results are kept in the data directory"

    def finish(self, state: str, error: str | None = None) -> None:
        if state == "cancelled" and self._queue.stopping and not self.cancel_requested.is_set():
            state, error = "interrupted", "the service was stopped while the job was running; raw data is kept"
        stored = self._publish()  # what a failed or cancelled job acquired is reprocessed from the store too
        if stored is not None:
            error = f"{error}; {stored}" if error else stored
        if state == "succeeded":
            self.progress("done", self.job.total or 0, self.job.total or 0, 1.0)
        record = self._queue.store.finish(self.id, state, error)
        self._queue._forget(self.id)
        if record.state == state:
            self._queue.publish(self.id, "state", error)
        # else the job had already ended (e.g. processing failed, then the acquisition saw the stop request):
        # its first outcome stands and was announced then.


def configured_lanes(config: JobStoreConfig) -> tuple[str, ...]:
    """The lanes a service instance runs by its ``[jobstore]`` section."""
    return tuple(lane for lane, on in (("hardware", config.hardware), ("offline", config.offline)) if on)


class JobQueue:
    """Runs the jobs of ``store`` on ``instrument``, writing under ``data``: those of ``lanes`` (the hardware lane
    for the store's head only), each held with a lease of ``lease_s`` that a heartbeat renews."""

    def __init__(self, store: Store, data: DataDir, instrument: Instrument, bus: EventBus, *,
                 lanes: Iterable[str] = LANES, lease_s: float = DEFAULT_LEASE_S) -> None:
        self.store = store
        self.lanes = tuple(lanes)
        self.lease_s = lease_s
        self.data = data
        self.instrument = instrument
        self.bus = bus
        self.calibrations = MlaCalibrations(data.root / "calibrations" / "mla")
        self.stopping = False
        self._wake = threading.Condition()
        self._running: dict[str, JobContext] = {}
        self._running_lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._halt = threading.Event()
        self._relayed: dict[str, tuple] = {}
        self._relayed_at = time.time()
        self.interrupted_at_start: list[str] = []

    # -- lifecycle -------------------------------------------------------------------------------------------
    def start(self) -> None:
        """Take the head (:class:`HeadInUse` if another live instance has it), interrupt what this instance ran
        before it stopped, and start the workers and the heartbeat."""
        if "hardware" in self.lanes:
            holder = self.store.claim_head(self.store.head, self.lease_s)
            if holder is not None:
                raise HeadInUse(f"jobstore.head: head {self.store.head!r} is run by instance {holder!r}; stop it "
                                f"first (or wait {self.lease_s:g} s after it crashed), or make this instance "
                                f"processing-only (jobstore.hardware = false)")
        self.interrupted_at_start = self.store.interrupt_running()
        for job_id in self.interrupted_at_start:
            log.warning("job %s was running when its service instance stopped: now interrupted", job_id)
        if self.interrupted_at_start and self.data.storage.url is not None:
            # What they acquired went unpublished with the crash; uploading it must not hold up the start.
            threading.Thread(target=self._publish_interrupted, args=(list(self.interrupted_at_start),),
                             name="omm3d-publish-interrupted", daemon=True).start()
        for lane in self.lanes:
            # One hardware worker (one instrument); the offline lane as many as [processing] concurrency says, each
            # claiming its own jobs one at a time.
            count = self.instrument.config.processing.concurrency if lane == "offline" else 1
            for n in range(count):
                self._thread(self._work, lane if count == 1 else f"{lane}-{n}", lane)
        self._thread(self._heartbeat, "heartbeat")

    def _thread(self, target: Callable, name: str, *args: object) -> None:
        thread = threading.Thread(target=target, args=args, name=f"omm3d-{name}", daemon=True)
        thread.start()
        self._threads.append(thread)

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop taking jobs; a running job stops at its next slice and is recorded as ``interrupted``."""
        self.stopping = True
        self._halt.set()
        self.wake()
        deadline = time.monotonic() + timeout_s
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        if "hardware" in self.lanes and not any(thread.is_alive() for thread in self._threads):
            self.store.release_head(self.store.head)

    def wake(self) -> None:
        with self._wake:
            self._wake.notify_all()

    # -- requests --------------------------------------------------------------------------------------------
    def cancel(self, job_id: str) -> JobRecord:
        """Cancel a queued job at once, or ask a running one to stop at its next slice."""
        with self._running_lock:
            context = self._running.get(job_id)
        if context is not None:
            context.cancel_requested.set()
            return self.store.job(job_id)
        job = self.store.finish(job_id, "cancelled", "cancelled before it started", from_states=("queued",),
                                as_owner=True)
        if job.state == "running":  # on another instance (or claimed here just now): the heartbeat passes it on
            return self.store.request_cancel(job_id)
        self.publish(job_id, "state", job.error)
        return job

    def publish(self, job_id: str, kind: str, message: str | None = None) -> None:
        job = self.store.job(job_id)
        self.bus.publish(job_id, {
            "type": kind, "job": job_id, "state": job.state, "message": message,
            "progress": job.progress,
        })

    # -- workers ---------------------------------------------------------------------------------------------
    def _work(self, lane: str) -> None:
        while not self.stopping:
            # While the emergency stop is latched nothing moves: hardware jobs wait in the queue until reset.
            job = None if lane == "hardware" and self.instrument.emergency_stopped else self.store.claim_next(
                lane=lane, head=self.store.head if lane == "hardware" else None, lease_s=self.lease_s)
            if job is None:
                with self._wake:
                    self._wake.wait(timeout=0.5)
                continue
            context = JobContext(self, job)
            with self._running_lock:
                self._running[job.id] = context
            self.publish(job.id, "state")
            try:
                self._run(context)
            except Exception as exc:  # a bug must fail the job loudly, not kill the worker
                if is_disk_full(exc):  # not a bug: say what the operator must do
                    log.error("job %s: %s", job.id, disk_full_message(exc))
                    release_reserve(self.data.root)  # room for the database to record it
                    context.finish("failed", disk_full_message(exc))
                else:
                    log.error("job %s: %s", job.id, traceback.format_exc())
                    context.finish("failed", f"internal error: {type(exc).__name__}: {exc}")

    def _heartbeat(self) -> None:
        interval = min(self.lease_s / 4, HEARTBEAT_MAX_S)
        while not self._halt.wait(interval):
            try:
                self._beat()
            except Exception:  # the database may be away for a moment: try again at the next beat
                log.error("heartbeat: %s", traceback.format_exc())

    def _publish_interrupted(self, job_ids: list[str]) -> None:
        """Publish the jobs interrupted at start-up to the object store, as their end would have: those this data
        directory holds (another instance's expired job has its files elsewhere and is skipped)."""
        for job_id in job_ids:
            failed = storage.publish_job(self.data, job_id)
            if failed is None and self.data.job(job_id).is_dir():
                log.info("job %s: what it acquired before the interruption is in the object store", job_id)

    def _beat(self) -> None:
        # The contexts are taken before the renewal: each was claimed (committed) before it, so one missing from
        # the renewed jobs was interrupted by another instance after this one's lease ran out. It stops.
        with self._running_lock:
            running = dict(self._running)
        renewed, cancels = self.store.heartbeat(self.lease_s)
        for job_id, context in running.items():
            if job_id in cancels or job_id not in renewed:
                context.cancel_requested.set()
        for job_id in self.store.interrupt_expired():
            log.warning("job %s: its instance stopped renewing its lease: now interrupted", job_id)
            self.publish(job_id, "state", self.store.job(job_id).error)
        self._relay()

    def _relay(self) -> None:
        """Publish on this instance's bus what changed in the jobs other instances run, so that an event stream
        opened here follows a job that runs there (each bus is one process's)."""
        since, self._relayed_at = self._relayed_at - RELAY_WINDOW_S, time.time()
        relayed = {}
        for job in self.store.remote_jobs(since):
            relayed[job.id] = seen = (job.state, job.phase, job.done, len(job.warnings))
            before = self._relayed.get(job.id)
            if before != seen:
                self.bus.publish(job.id, {
                    "type": "state" if before is None or before[0] != job.state else "progress", "job": job.id,
                    "state": job.state, "message": job.error, "progress": job.progress})
        self._relayed = relayed  # a job missing from the answer finished before the window: nobody waits for it

    def _forget(self, job_id: str) -> None:
        with self._running_lock:
            self._running.pop(job_id, None)

    def _run(self, context: JobContext) -> None:
        spec = SPEC.validate_python(context.job.spec)
        KINDS[spec.kind].run(self, context, spec)
