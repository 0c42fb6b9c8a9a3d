"""Z-sweep acquisition on the instrument, writing the raw data as it goes.

Each frame is written as ``raw/frame_KKKK.tiff`` and ``raw/acquisition.json`` (targets, positions read back,
timestamps, exposures per slice, and whether the sweep completed) is rewritten after every slice, both atomically:
whatever stops the sweep — a fault, a cancel, an emergency stop, the service being killed — the slices gathered so
far are on disk and described.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import tifffile

from api_schemas import ZSweepSpec, z_positions
from drivers.errors import DeviceError
from drivers.instrument import EmergencyStopped, Instrument
from service.files import atomic_path, write_json

ACQUISITION_FILE = "acquisition.json"
DEFAULT_LIGHT_PCT = 50.0
"""Intensity of the light's first channel when a Z-sweep does not say (a sweep in the dark measures nothing)."""


class JobCancelled(Exception):
    """The job was cancelled between two slices."""


@dataclass
class SliceRecord:
    index: int
    z_target_um: float
    z_um: float
    """Stage position read back right after the exposure."""
    file: str
    frame_id: int
    timestamp_ns: int
    host_time_s: float
    exposure_us: float
    gain_db: float
    pixel_format: str


class RawWriter:
    """Writes frames and the acquisition record of one job's ``raw/`` directory."""

    def __init__(self, raw_dir: Path, header: dict) -> None:
        self.dir = raw_dir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.header = header
        self.slices: list[SliceRecord] = []
        self._save(complete=False)

    def add(self, index: int, z_target_um: float, z_um: float, frame) -> SliceRecord:
        name = f"frame_{index:04d}.tiff"
        with atomic_path(self.dir / name) as tmp:
            tifffile.imwrite(tmp, frame.image, metadata={"z_um": z_um, **frame.metadata()})
        record = SliceRecord(index=index, z_target_um=z_target_um, z_um=z_um, file=name, frame_id=frame.frame_id,
                             timestamp_ns=frame.timestamp_ns, host_time_s=frame.host_time_s,
                             exposure_us=frame.exposure_us, gain_db=frame.gain_db, pixel_format=frame.pixel_format)
        self.slices.append(record)
        self._save(complete=False)
        return record

    def finish(self, complete: bool, reason: str = "") -> None:
        self._save(complete=complete, reason=reason)

    def _save(self, complete: bool, reason: str = "") -> None:
        write_json(self.dir / ACQUISITION_FILE, {**self.header, "complete": complete, "stopped_because": reason,
                                                 "slices": [asdict(s) for s in self.slices]})


def read_raw(raw_dir: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """The stack (K, H, W), the stage positions read back (K,) in µm, and the acquisition record."""
    record = json.loads((raw_dir / ACQUISITION_FILE).read_text(encoding="utf-8"))
    slices = record["slices"]
    if not slices:
        raise ValueError(f"{raw_dir}: no frames were acquired")
    stack = np.stack([tifffile.imread(raw_dir / s["file"]) for s in slices])
    return stack, np.array([s["z_um"] for s in slices], dtype=np.float64), record


def acquire_zsweep(
    instrument: Instrument,
    job_id: str,
    spec: ZSweepSpec,
    writer: RawWriter,
    on_slice: Callable[[SliceRecord, np.ndarray], None],
    cancelled: Callable[[], bool],
    warn: Callable[[str], None],
) -> list[SliceRecord]:
    """Move, settle, expose and read back for every height of ``spec``, holding the hardware for ``job_id``.

    ``on_slice`` gets each slice as soon as it is on disk (the processing consumes it while the stage moves on).
    Raises :class:`JobCancelled`, :class:`~drivers.instrument.EmergencyStopped`, or the device's
    :class:`~drivers.errors.DeviceError`; the hardware is left safe (stage stopped, light off) in every case,
    and ``writer`` records why the sweep stopped.
    """
    targets = z_positions(spec.z_um)
    try:
        with instrument.session(job_id) as head:
            stage, camera, config = head.stage, head.camera, head.config
            if not stage.is_referenced():
                warn("the stage was not referenced; it was homed before the sweep")
                stage.home(timeout_s=config.stage.home_timeout_s)
            settings = camera.configure(exposure_us=spec.exposure_us, gain_db=spec.gain_db)
            light = spec.light if spec.light is not None else {head.light.channels()[0]: DEFAULT_LIGHT_PCT}
            head.light.apply(light)
            frame_timeout_s = config.camera.timeout_s + settings.exposure_us * 1e-6
            for index, z_target in enumerate(targets):
                if cancelled():
                    raise JobCancelled(f"cancelled after {index} of {len(targets)} slices")
                head.check_not_stopped()
                distance_um = abs(z_target - stage.position_um())
                stage.move_and_wait(z_target, timeout_s=config.stage.timeout_s + 2.0 * distance_um
                                    / stage.velocity_um_s())
                head.check_not_stopped()
                if spec.settle_s is not None:
                    time.sleep(spec.settle_s)
                else:
                    head.settle()
                frame = camera.grab(1, timeout_s=frame_timeout_s)[0]
                head.check_not_stopped()
                record = writer.add(index, z_target, stage.position_um(), frame)
                on_slice(record, frame.image)
    except DeviceError as exc:
        if instrument.emergency_stopped and not isinstance(exc, EmergencyStopped):
            # After an emergency stop the stage or camera usually fails too (aborted move, stopped acquisition);
            # the operator's reason is the one to report.
            try:
                instrument.check_not_stopped()
            except EmergencyStopped as stop:
                writer.finish(complete=False, reason=str(stop))
                raise stop from exc
        writer.finish(complete=False, reason=str(exc))
        raise
    except BaseException as exc:
        writer.finish(complete=False, reason=str(exc) or type(exc).__name__)
        raise
    writer.finish(complete=True)
    return writer.slices
