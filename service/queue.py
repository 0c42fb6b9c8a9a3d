"""The persistent job queue and its workers.

Two worker threads take jobs from the store in submission order: the *hardware* worker runs the kinds that need the
instrument (one at a time: it holds :meth:`Instrument.session` while acquiring), the *offline* worker runs the kinds
that only process stored data. A Z-sweep's processing runs on a thread of its own that consumes each slice as it
arrives; once the last frame is taken the hardware worker releases the instrument and starts the next job while
that thread finishes the results, so processing overlaps the next acquisition.

State changes and progress go to the store (so they survive a restart) and to the event bus (for SSE).
"""

from __future__ import annotations

import json
import logging
import queue as stdqueue
import threading
import time
import traceback
from contextlib import nullcontext
from pathlib import Path
from typing import Callable

import numpy as np
from pydantic import TypeAdapter

from api_schemas import HARDWARE_KINDS, JobSpec, ProcessSpec, ReprocessSpec, ZSweepSpec, z_positions
from api_schemas.jobs import BurstSpec, CalibrateMlaSpec, SnapshotSpec
from drivers.config import CalibrationConfig
from drivers.errors import DeviceError
from drivers.instrument import EmergencyStopped, Instrument
from service import lightfield
from service.acquire import JobCancelled, RawWriter, acquire_frames, acquire_zsweep, read_raw
from service.calibrations import MlaCalibration, MlaCalibrations, NoCalibration
from service.events import EventBus
from service.files import DataDir, write_json
from service.pipeline import Pipeline, ProgressCallback, result_record, run_info
from service.stacks import load_stack
from service.store import JobRecord, Store

log = logging.getLogger("omm3d.queue")
SPEC = TypeAdapter(JobSpec)
OFFLINE_KINDS = frozenset({"process", "reprocess"})
FRAME_SPECS = (CalibrateMlaSpec, SnapshotSpec, BurstSpec)
"""Kinds that take frames at one height (rather than a Z-sweep) and process them once all are in."""

# Share of the overall progress that acquisition takes in a Z-sweep; the rest is finishing the processing.
_ACQUISITION_SHARE = 0.9


class JobContext:
    """What a running job reports through: progress, warnings, the final state, and whether to stop."""

    def __init__(self, job_queue: "JobQueue", job: JobRecord) -> None:
        self.id = job.id
        self.job = job
        self._queue = job_queue
        self.cancel_requested = threading.Event()

    def cancelled(self) -> bool:
        return self.cancel_requested.is_set() or self._queue.stopping

    def progress(self, phase: str, done: int, total: int, fraction: float, eta_s: float | None = None) -> None:
        self._queue.store.set_progress(self.id, phase, done, total, min(1.0, fraction), eta_s)
        self._queue.publish(self.id, "progress")

    def processing_progress(self, total: int) -> ProgressCallback:
        """The callback of a long processing step (AFVA training): reports it after the acquisition's share, with
        the step's time estimate, and stops it with :class:`JobCancelled` when the job is to stop."""
        def report(fraction: float, eta_s: float) -> None:
            if self.cancelled():
                raise JobCancelled("cancelled while processing")
            self.progress("processing", total, total, _ACQUISITION_SHARE + (1 - _ACQUISITION_SHARE) * fraction,
                          eta_s)
        return report

    def warn(self, message: str) -> None:
        log.warning("job %s: %s", self.id, message)
        self._queue.store.add_warning(self.id, message)
        self._queue.publish(self.id, "warning", message)

    def finish(self, state: str, error: str | None = None) -> None:
        if state == "cancelled" and self._queue.stopping and not self.cancel_requested.is_set():
            state, error = "interrupted", "the service was stopped while the job was running; raw data is kept"
        if state == "succeeded":
            self.progress("done", self.job.total or 0, self.job.total or 0, 1.0)
        record = self._queue.store.finish(self.id, state, error)
        self._queue._forget(self.id)
        if record.state == state:
            self._queue.publish(self.id, "state", error)
        # else the job had already ended (e.g. processing failed, then the acquisition saw the stop request):
        # its first outcome stands and was announced then.


class JobQueue:
    """Runs the jobs of ``store`` on ``instrument``, writing under ``data``."""

    def __init__(self, store: Store, data: DataDir, instrument: Instrument, bus: EventBus) -> None:
        self.store = store
        self.data = data
        self.instrument = instrument
        self.bus = bus
        self.calibrations = MlaCalibrations(data.root / "calibrations" / "mla")
        self.stopping = False
        self._wake = threading.Condition()
        self._running: dict[str, JobContext] = {}
        self._running_lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self.interrupted_at_start: list[str] = []

    # -- lifecycle -------------------------------------------------------------------------------------------
    def start(self) -> None:
        self.interrupted_at_start = self.store.interrupt_running()
        for job_id in self.interrupted_at_start:
            log.warning("job %s was running when the service stopped: now interrupted", job_id)
        for name, kinds in (("hardware", HARDWARE_KINDS), ("offline", OFFLINE_KINDS)):
            thread = threading.Thread(target=self._work, args=(kinds, name == "hardware"), name=f"omm3d-{name}",
                                      daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop taking jobs; a running job stops at its next slice and is recorded as ``interrupted``."""
        self.stopping = True
        self.wake()
        deadline = time.monotonic() + timeout_s
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))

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
        job = self.store.finish(job_id, "cancelled", "cancelled before it started", from_states=("queued",))
        self.publish(job_id, "state", job.error)
        return job

    def publish(self, job_id: str, kind: str, message: str | None = None) -> None:
        job = self.store.job(job_id)
        self.bus.publish(job_id, {
            "type": kind, "job": job_id, "state": job.state, "message": message,
            "progress": job.progress,
        })

    # -- workers ---------------------------------------------------------------------------------------------
    def _work(self, kinds: frozenset[str], hardware: bool) -> None:
        while not self.stopping:
            # While the emergency stop is latched nothing moves: hardware jobs wait in the queue until reset.
            job = None if hardware and self.instrument.emergency_stopped else self.store.claim_next(kinds)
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
                log.error("job %s: %s", job.id, traceback.format_exc())
                context.finish("failed", f"internal error: {type(exc).__name__}: {exc}")

    def _forget(self, job_id: str) -> None:
        with self._running_lock:
            self._running.pop(job_id, None)

    def _run(self, context: JobContext) -> None:
        spec = SPEC.validate_python(context.job.spec)
        job_dir = self.data.job(context.id)
        # Stage positions are calibrated (a reprocess with the calibration the raw data was taken with, so it
        # reproduces); the heights of an uploaded stack are the client's own.
        if isinstance(spec, ReprocessSpec):
            source = json.loads((self.data.job(spec.job) / "job.json").read_text(encoding="utf-8"))
            px_um = float(source["px_um"])
            calibration = CalibrationConfig.model_validate(source["instrument"]["config"]["calibration"])
        elif isinstance(spec, ProcessSpec):
            px_um, calibration = spec.px_um or self.instrument.config.optics.px_um, None
        else:
            px_um, calibration = self.instrument.config.optics.px_um, self.instrument.config.calibration
        info = run_info(context.job, px_um, self.instrument)
        write_json(job_dir / "job.json", info)
        if isinstance(spec, FRAME_SPECS):
            self._run_frames(context, spec, job_dir, info)
            return
        try:
            pipeline = Pipeline(spec.outputs, spec.processing, px_um, job_dir / "results", info, calibration)
        except ValueError as exc:
            context.finish("failed", f"processing options: {exc}")
            return
        if isinstance(spec, ZSweepSpec):
            self._run_zsweep(context, spec, job_dir, pipeline)
        else:
            self._run_offline(context, spec, pipeline)

    def _run_zsweep(self, context: JobContext, spec: ZSweepSpec, job_dir: Path, pipeline: Pipeline) -> None:
        total = len(z_positions(spec.z_um))
        context.job.total = total
        context.progress("acquiring", 0, total, 0.0)
        consumer = _SliceConsumer(pipeline, context, finish=lambda: self._write_results(context, pipeline))
        writer = RawWriter(job_dir / "raw", header={"job": context.id, "z_target_um": z_positions(spec.z_um)})

        def on_slice(record, image: np.ndarray) -> None:
            consumer.put(image, record.z_um)
            done = record.index + 1
            context.progress("acquiring", done, total, _ACQUISITION_SHARE * done / total)

        try:
            acquire_zsweep(self.instrument, context.id, spec, writer, on_slice, context.cancelled, context.warn)
        except JobCancelled as exc:
            consumer.abort()
            context.finish("cancelled", f"{exc}; raw data is kept")
        except DeviceError as exc:
            consumer.abort()
            context.finish("failed", self._device_failure(exc, len(writer.slices), total, "slices"))
        except BaseException:
            consumer.abort()
            raise
        else:
            consumer.close()

    def _device_failure(self, exc: DeviceError, done: int, total: int, what: str) -> str:
        reason = f"emergency stop: {self.instrument.emergency_reason}" if isinstance(exc, EmergencyStopped) \
            else str(exc)
        return (f"{reason}; {done} of {total} {what} were acquired and are kept as raw data; stage stop and light "
                "off were commanded")

    def _run_frames(self, context: JobContext, spec: CalibrateMlaSpec | SnapshotSpec | BurstSpec, job_dir: Path,
                    info: dict) -> None:
        """Frames at one height, then calibration, light-field depth or super-resolution (:mod:`service.lightfield`).

        The processing runs on the hardware worker after the instrument is released; these jobs take few frames.
        """
        config = self.instrument.config
        autostereoscopic = lightfield.is_autostereoscopic(config)
        if not autostereoscopic and not isinstance(spec, BurstSpec):
            context.finish("failed", f"{spec.kind} needs the autostereoscopic camera; this instrument's optics are "
                                     f"{config.optics.kind!r}")
            return
        calibration: MlaCalibration | None = None
        if autostereoscopic and not isinstance(spec, CalibrateMlaSpec):
            # Checked at submission too; here for a calibration store changed since (e.g. restored backup).
            try:
                calibration = self.calibrations.current()
            except NoCalibration as exc:
                context.finish("failed", str(exc))
                return
        total = spec.frames
        context.job.total = total
        context.progress("acquiring", 0, total, 0.0)
        writer = RawWriter(job_dir / "raw", header={"job": context.id, "kind": spec.kind, "z_target_um": spec.z_um})
        world = self.instrument.simulator
        scene = (lambda: lightfield.simulated_white_target(world)) \
            if isinstance(spec, CalibrateMlaSpec) and world is not None else nullcontext
        try:
            frames = acquire_frames(
                self.instrument, context.id, spec, total, writer, context.cancelled, context.warn, z_um=spec.z_um,
                interval_s=spec.interval_s if isinstance(spec, BurstSpec) else 0.0, scene=scene,
                on_frame=lambda i: context.progress("acquiring", i + 1, total, _ACQUISITION_SHARE * (i + 1) / total))
        except JobCancelled as exc:
            context.finish("cancelled", f"{exc}; raw data is kept")
            return
        except DeviceError as exc:
            context.finish("failed", self._device_failure(exc, len(writer.slices), total, "frames"))
            return
        context.progress("processing", total, total, _ACQUISITION_SHARE)
        z_read_um = float(np.mean([s.z_um for s in writer.slices]))
        z_um = config.calibration.z_scale * z_read_um + config.calibration.z_offset_um
        results = job_dir / "results"
        started = time.perf_counter()
        summary: dict = {"z_um": z_um, "frames": total}
        progress = context.processing_progress(total)
        try:
            if isinstance(spec, CalibrateMlaSpec):
                grid, white, geometry = lightfield.calibrate(frames, spec, config)
                record = self.calibrations.save(grid, white, geometry, job=context.id, frames=total)
                results.mkdir(parents=True, exist_ok=True)
                grid.save(results / "grid.json")
                summary["calibration"] = record
                files = [("grid.json", f"Lenslet grid of calibration {record['version']} (now current).")]
            elif isinstance(spec, SnapshotSpec):
                summary["lightfield"], files = lightfield.snapshot(frames, calibration, spec, z_um, results,
                                                                   context.warn, progress)
            else:
                timestamps_ns = [record.frame["timestamp_ns"] for record in writer.slices]
                summary["burst"], files = lightfield.burst(frames, timestamps_ns, spec, calibration, z_um, results,
                                                           context.warn, progress)
        except JobCancelled as exc:
            context.finish("cancelled", f"{exc}; raw data is kept")
            return
        except (ValueError, FileNotFoundError) as exc:
            context.finish("failed", f"processing failed: {exc}; raw data is kept")
            return
        if calibration is not None:
            summary["mla_calibration"] = lightfield.calibration_summary(calibration.record)
        summary["timings_s"] = {"processing": round(time.perf_counter() - started, 4)}
        write_json(results / "report.json", {"job": context.id, "kind": spec.kind, **summary,
                                             "spec": spec.model_dump(mode="json"), "run": info})
        files.append(("report.json", "Summary numbers, timings, all settings, instrument and software versions."))
        context.progress("writing", total, total, _ACQUISITION_SHARE)
        for name, description in files:
            self.store.add_result(result_record(results, context.id, name, description))
        context.finish("succeeded")

    def _run_offline(self, context: JobContext, spec: ProcessSpec | ReprocessSpec, pipeline: Pipeline) -> None:
        if isinstance(spec, ProcessSpec):
            fmt = self.store.upload(spec.upload).format
            stack = load_stack(self.data.upload_stack(spec.upload, fmt), fmt)
            z_um = np.asarray(z_positions(spec.z_um), dtype=np.float64)
        else:
            stack, z_um = read_raw(self.data.raw(spec.job))
        total = len(z_um)
        context.job.total = total
        try:
            for index in range(total):
                if context.cancelled():
                    context.finish("cancelled", f"cancelled after {index} of {total} slices")
                    return
                pipeline.add(stack[index], float(z_um[index]))
                context.progress("processing", index + 1, total, _ACQUISITION_SHARE * (index + 1) / total)
            self._write_results(context, pipeline)
        except ValueError as exc:
            context.finish("failed", f"processing failed: {exc}")

    def _write_results(self, context: JobContext, pipeline: Pipeline) -> None:
        total = context.job.total
        context.progress("processing", total, total, _ACQUISITION_SHARE)
        try:
            results = pipeline.finish(context.id, context.warn, context.processing_progress(total))
        except JobCancelled as exc:
            context.finish("cancelled", f"{exc}; raw data is kept")
            return
        for result in results:
            self.store.add_result(result)
        context.finish("succeeded")


class _SliceConsumer:
    """The processing thread of one Z-sweep: takes slices from a queue so acquisition never waits for it.

    If processing fails, the job fails with that reason and the acquisition is asked to stop (raw data is kept).
    """

    _END = object()

    def __init__(self, pipeline: Pipeline, context: JobContext, finish: Callable[[], None]) -> None:
        self._pipeline = pipeline
        self._context = context
        self._finish = finish
        self._queue: stdqueue.Queue = stdqueue.Queue()
        self._aborted = False
        self._thread = threading.Thread(target=self._run, name=f"omm3d-process-{context.id}", daemon=True)
        self._thread.start()

    def put(self, image: np.ndarray, z_um: float) -> None:
        self._queue.put((image, z_um))

    def abort(self) -> None:
        self._aborted = True
        self._queue.put(self._END)

    def close(self) -> None:
        self._queue.put(self._END)

    def _run(self) -> None:
        try:
            while (item := self._queue.get()) is not self._END:
                if not self._aborted:
                    self._pipeline.add(*item)
            if not self._aborted:
                self._finish()
        except Exception as exc:
            log.error("job %s processing: %s", self._context.id, traceback.format_exc())
            self._context.finish("failed", f"processing failed: {type(exc).__name__}: {exc}; raw data is kept")
            self._context.cancel_requested.set()
