"""``calibrate_mla``, ``snapshot`` and ``burst``: frames at one height, then the MLA calibration, light-field depth
or super-resolution (:mod:`service.lightfield`).

The processing runs on the hardware worker after the instrument is released (these jobs take few frames); its
heavy steps, light-field depth and super-resolution, go through :mod:`service.executor`, so a cluster can take them.
The MLA calibration stays here: it stores the grid in this service's calibration store.
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from typing import TYPE_CHECKING

import numpy as np
import tifffile

from api_schemas.jobs import BurstSpec, CalibrateMlaSpec, SnapshotSpec
from drivers.errors import DeviceError
from service import executor, lightfield
from service.acquire import JobCancelled, RawWriter, acquire_frames
from service.calibrations import NO_CALIBRATION, MlaCalibration, NoCalibration
from service.errors import ApiError
from service.files import write_json
from service.kinds.common import ACQUISITION_SHARE, JobKind, check_capture, device_failure, prepare
from service.pipeline import HeightMap, result_record

if TYPE_CHECKING:
    from service.deps import Service
    from service.queue import JobContext, JobQueue

FrameSpec = CalibrateMlaSpec | SnapshotSpec | BurstSpec


def check(svc: "Service", spec: FrameSpec) -> None:
    """The light-field kinds need the autostereoscopic camera, and all but the calibration a stored grid; the
    height and the light's channels must be the instrument's."""
    optics = svc.instrument.config.optics.kind
    if optics != "autostereoscopic" and not isinstance(spec, BurstSpec):
        raise ApiError(422, f"{spec.kind} needs the autostereoscopic camera; this instrument's optics are "
                            f"{optics!r}", field="kind")
    if optics == "autostereoscopic" and not isinstance(spec, CalibrateMlaSpec) \
            and svc.queue.calibrations.current_record() is None:
        raise ApiError(409, NO_CALIBRATION)
    check_capture(svc, spec, [] if spec.z_um is None else [spec.z_um])


def run(queue: "JobQueue", context: "JobContext", spec: FrameSpec) -> None:
    config = queue.instrument.config
    job_dir, info = prepare(queue, context, config.optics.px_um)
    autostereoscopic = lightfield.is_autostereoscopic(config)
    if not autostereoscopic and not isinstance(spec, BurstSpec):
        context.finish("failed", f"{spec.kind} needs the autostereoscopic camera; this instrument's optics are "
                                 f"{config.optics.kind!r}")
        return
    calibration: MlaCalibration | None = None
    if autostereoscopic and not isinstance(spec, CalibrateMlaSpec):
        # Checked at submission too; here for a calibration store changed since (e.g. restored backup).
        try:
            calibration = queue.calibrations.current()
        except NoCalibration as exc:
            context.finish("failed", str(exc))
            return
    total = spec.frames
    context.job.total = total
    context.progress("acquiring", 0, total, 0.0)
    writer = RawWriter(job_dir / "raw", header={"job": context.id, "kind": spec.kind, "z_target_um": spec.z_um})
    world = queue.instrument.simulator
    scene = (lambda: lightfield.simulated_white_target(world)) \
        if isinstance(spec, CalibrateMlaSpec) and world is not None else nullcontext
    try:
        frames = acquire_frames(
            queue.instrument, context.id, spec, total, writer, context.cancelled, context.warn, z_um=spec.z_um,
            interval_s=spec.interval_s if isinstance(spec, BurstSpec) else 0.0, scene=scene,
            on_frame=lambda i: context.progress("acquiring", i + 1, total, ACQUISITION_SHARE * (i + 1) / total))
    except JobCancelled as exc:
        context.finish("cancelled", f"{exc}; raw data is kept")
        return
    except DeviceError as exc:
        context.finish("failed", device_failure(queue.instrument, exc, len(writer.slices), total, "frames"))
        return
    context.progress("processing", total, total, ACQUISITION_SHARE)
    z_read_um = float(np.mean([s.z_um for s in writer.slices]))
    z_um = config.calibration.z_scale * z_read_um + config.calibration.z_offset_um
    results = job_dir / "results"
    started = time.perf_counter()
    summary: dict = {"z_um": z_um, "frames": total}
    progress = context.processing_progress(total)
    run = executor.runner(queue, context)
    identity = {"info": info, "height_calibration": config.calibration}  # for depth.x3p's instrument record
    depth: dict | None = None
    try:
        if isinstance(spec, CalibrateMlaSpec):
            grid, white, geometry = lightfield.calibrate(frames, spec, config)
            record = queue.calibrations.save(grid, white, geometry, job=context.id, frames=total)
            results.mkdir(parents=True, exist_ok=True)
            grid.save(results / "grid.json")
            summary["calibration"] = record
            files = [("grid.json", f"Lenslet grid of calibration {record['version']} (now current).")]
        elif isinstance(spec, SnapshotSpec):
            summary["lightfield"], files = lightfield.snapshot(frames, calibration, spec, z_um, results,
                                                               context.warn, run, progress, **identity)
            depth = summary["lightfield"]
        else:
            timestamps_ns = [record.frame["timestamp_ns"] for record in writer.slices]
            summary["burst"], files = lightfield.burst(frames, timestamps_ns, spec, calibration, z_um, results,
                                                       context.warn, run, progress, **identity)
            depth = summary["burst"].get("lightfield")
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
    context.progress("writing", total, total, ACQUISITION_SHARE)
    # The light-field depth is handed on as written: service.lightfield keeps its arrays to itself.
    height_map = None if depth is None else HeightMap(tifffile.imread(results / "depth.tiff"), float(depth["px_um"]))
    context.succeed([result_record(results, context.id, name, description) for name, description in files],
                    height_map)


CALIBRATE_MLA = JobKind("calibrate_mla", check, run, lane="hardware")
SNAPSHOT = JobKind("snapshot", check, run, lane="hardware")
BURST = JobKind("burst", check, run, lane="hardware")
