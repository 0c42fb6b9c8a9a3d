"""``process`` (an uploaded stack at the client's heights) and ``reprocess`` (a finished Z-sweep's raw data with
new options): processing only, on the offline worker."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from api_schemas import MIN_SLICES, JobState, ProcessingOptions, ProcessSpec, ReprocessSpec, z_positions
from drivers.config import CalibrationConfig, StorageConfig
from service import executor, storage
from service.acquire import SLICES_FILE, JobCancelled, read_raw, read_slices
from service.errors import ApiError
from service.kinds.common import ACQUISITION_SHARE, JobKind, check_regions, pipeline_for, prepare
from service.pipeline import Focus, FocusOutputs
from service.stacks import HEIGHT_MAP_FORMATS, load_stack

RAW_SLICES = f"raw/{SLICES_FILE}"

if TYPE_CHECKING:
    from service.deps import Service
    from service.queue import JobContext, JobQueue


def check_process(svc: "Service", spec: ProcessSpec) -> None:
    """The upload exists, the regions fit its slices, and a height is given for each slice."""
    upload = svc.store.upload(spec.upload)
    if upload is None:
        raise ApiError(422, f"no upload {spec.upload!r}", field="upload")
    if upload.format in HEIGHT_MAP_FORMATS:
        raise ApiError(422, f"upload {spec.upload} is a height map ({upload.format}), not a focus stack: there is "
                            f"nothing to process; evaluate it instead", field="upload")
    check_regions(spec, upload.shape[2], upload.shape[1])
    count = len(z_positions(spec.z_um))
    if count != upload.shape[0]:
        raise ApiError(422, f"{count} heights given for an upload of {upload.shape[0]} slices", field="z_um")


def check_reprocess(svc: "Service", spec: ReprocessSpec) -> None:
    """The source is a finished Z-sweep with enough raw slices."""
    source = svc.store.job(spec.job)
    if source is None or source.kind != "zsweep":
        raise ApiError(422, f"no Z-sweep job {spec.job!r}", field="job")
    if not JobState(source.state).finished:
        raise ApiError(422, f"job {spec.job} is {source.state}; reprocess it once it has finished", field="job")
    try:  # from the data directory, or the store of record (a processing-only instance has no local copy)
        with storage.job_files(svc.data, spec.job, RAW_SLICES) as job_dir:
            count = len(read_slices(job_dir / "raw"))
    except (FileNotFoundError, storage.NotStored):
        count = 0
    except storage.StorageError as exc:
        raise ApiError(502, str(exc), field="job") from None
    if count < MIN_SLICES:
        raise ApiError(422, f"job {spec.job} has {count} raw slice(s); at least {MIN_SLICES} are needed",
                       field="job")


def process_stack(stack_path: str, fmt: str | None, z_um: list[float] | None, outputs: list[str],
                  options: ProcessingOptions, calibration: CalibrationConfig | None, *,
                  progress: Callable[..., None], stored: StorageConfig | None = None) -> FocusOutputs:
    """The processing step of ``process`` and ``reprocess``, where :mod:`service.executor` runs it: reads the
    stack (an upload of format ``fmt`` at the heights ``z_um``, or with ``fmt`` ``None`` a Z-sweep's ``raw/``
    directory at the positions read back) and processes it. It takes the stack by path, not by value, so a
    worker of a cluster reads it from the data directory it shares with the service, and a worker that dies is
    replaced without the service sending ~30 MB again. ``stack_path`` may be the stack's URL in the ``stored``
    object store (:func:`service.storage.stack_url`): then it is read from there, each file checked against its
    manifest, with the credentials of this process's environment (none travel in the task).

    ``progress(phase, done, total, fraction, eta_s)`` is :meth:`service.queue.JobContext.progress`; raises
    :class:`service.acquire.JobCancelled` naming the slice when the job is to stop.
    """
    with storage.fetched(stored, stack_path) as path:
        if fmt is None:
            stack, heights = read_raw(path)
        else:
            stack, heights = load_stack(path, fmt), np.asarray(z_um, dtype=np.float64)
    focus = Focus(outputs, options, calibration)
    total = len(heights)
    for index in range(total):
        focus.add(stack[index], float(heights[index]))
        try:
            progress("processing", index + 1, total, ACQUISITION_SHARE * (index + 1) / total)
        except JobCancelled:
            raise JobCancelled(f"cancelled after {index + 1} of {total} slices") from None
    return focus.result(lambda fraction, eta_s: progress(
        "processing", total, total, ACQUISITION_SHARE + (1 - ACQUISITION_SHARE) * fraction, eta_s))


def run(queue: "JobQueue", context: "JobContext", spec: ProcessSpec | ReprocessSpec) -> None:
    # A reprocess uses the calibration the raw data was taken with, so it reproduces; the heights of an uploaded
    # stack are the client's own.
    config = queue.instrument.config
    # The stack by path when this process processes it and has it, else by its URL in the store.
    local = executor.executor_for(config.processing).address is None
    if isinstance(spec, ReprocessSpec):
        try:
            with storage.job_files(queue.data, spec.job, "job.json", RAW_SLICES) as job_dir:
                source = json.loads((job_dir / "job.json").read_text(encoding="utf-8"))
                context.job.total = len(read_slices(job_dir / "raw"))
        except storage.StorageError as exc:
            context.finish("failed", f"the raw data of job {spec.job}: {exc}")
            return
        px_um = float(source["px_um"])
        calibration = CalibrationConfig.model_validate(source["instrument"]["config"]["calibration"])
        stack: tuple = (storage.stack_url(queue.data, f"jobs/{spec.job}/raw", local=local), None, None)
    else:
        px_um, calibration = spec.px_um or config.optics.px_um, None
        fmt = queue.store.upload(spec.upload).format
        stack = (storage.stack_url(queue.data, f"uploads/{spec.upload}/stack.{fmt}", local=local), fmt,
                 z_positions(spec.z_um))
        context.job.total = len(stack[2])
    job_dir, info = prepare(queue, context, px_um)
    # The pipeline checks the options here and writes the files; the processing step runs where the executor runs it.
    pipeline = pipeline_for(context, spec, px_um, job_dir, info, calibration)
    if pipeline is None:
        return
    # AFVA trains a network: a GPU step; box aggregation is not.
    gpu = spec.processing.aggregation == "afva" and "sff" in spec.outputs
    try:
        outputs = executor.runner(queue, context)(process_stack, *stack, spec.outputs, spec.processing, calibration,
                                                  gpu=gpu, progress=context.progress,
                                                  stored=queue.data.storage)
        results = pipeline.write(outputs, context.id, context.warn)
    except JobCancelled as exc:
        context.finish("cancelled", f"{exc}; raw data is kept")
        return
    except ValueError as exc:
        context.finish("failed", f"processing failed: {exc}")
        return
    context.succeed(results, pipeline.height_map)


PROCESS = JobKind("process", check_process, run, lane="offline")
REPROCESS = JobKind("reprocess", check_reprocess, run, lane="offline")
