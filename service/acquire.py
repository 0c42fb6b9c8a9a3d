"""Acquisition on the instrument (Z-sweeps, and frames at one height), writing the raw data as it goes.

Each frame is written atomically as ``raw/frame_KKKK.tiff``, then described by one line appended (and fsynced) to
``raw/slices.jsonl``: target, position read back, timestamps, applied exposure. ``raw/acquisition.json`` holds the
sweep's header and, once it ends, whether it completed, why it stopped, and all slices. Whatever stops the sweep —
a fault, a cancel, an emergency stop, the service being killed — the slices gathered so far are on disk and
described; a line cut short by a crash is recognisably incomplete and skipped (its frame was not yet listed).
"""

from __future__ import annotations

import json
import math
import os
import time
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import tifffile

from api_schemas import ZSweepSpec, z_positions
from api_schemas.jobs import CaptureSettings
from drivers.errors import DeviceError
from drivers.instrument import EmergencyStopped, Instrument
from service.files import atomic_path, write_json

ACQUISITION_FILE = "acquisition.json"
SLICES_FILE = "slices.jsonl"
LIGHT_SETTLE_S = 0.01
"""Wait after switching the light before the first exposure (ten rise-time constants of the LED model)."""


class JobCancelled(Exception):
    """The job was cancelled between two slices."""


@dataclass
class SliceRecord:
    index: int
    z_target_um: float
    z_um: float
    """Stage position read back right after the exposure."""
    file: str
    frame: dict
    """The frame's metadata (:meth:`drivers.camera.base.Frame.metadata`: id, timestamps, applied exposure...)."""

    def as_dict(self) -> dict:
        return {"index": self.index, "z_target_um": self.z_target_um, "z_um": self.z_um, "file": self.file,
                **self.frame}


class RawWriter:
    """Writes frames and the acquisition record of one job's ``raw/`` directory."""

    def __init__(self, raw_dir: Path, header: dict) -> None:
        self.dir = raw_dir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.header = header
        self.slices: list[SliceRecord] = []
        write_json(self.dir / ACQUISITION_FILE, {**header, "complete": False, "stopped_because": "", "slices": None})
        self._log = (self.dir / SLICES_FILE).open("a", encoding="utf-8")

    def add(self, index: int, z_target_um: float, z_um: float, frame) -> SliceRecord:
        name = f"frame_{index:04d}.tiff"
        with atomic_path(self.dir / name) as tmp:
            tifffile.imwrite(tmp, frame.image, metadata={"z_um": z_um, **frame.metadata()})
        record = SliceRecord(index=index, z_target_um=z_target_um, z_um=z_um, file=name, frame=frame.metadata())
        self._log.write(json.dumps(record.as_dict()) + "\n")
        self._log.flush()
        os.fsync(self._log.fileno())
        self.slices.append(record)
        return record

    def finish(self, complete: bool, reason: str = "") -> None:
        self._log.close()
        write_json(self.dir / ACQUISITION_FILE, {**self.header, "complete": complete, "stopped_because": reason,
                                                 "slices": [s.as_dict() for s in self.slices]})


def read_slices(raw_dir: Path) -> list[dict]:
    """The slices recorded so far, also for a sweep that never finished (a crash's cut-off last line skipped)."""
    slices = []
    for line in (raw_dir / SLICES_FILE).read_text(encoding="utf-8").splitlines():
        try:
            slices.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return slices


def read_raw(raw_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """The stack (K, H, W) and the stage positions read back (K,) in µm."""
    slices = read_slices(raw_dir)
    if not slices:
        raise ValueError(f"{raw_dir}: no frames were acquired")
    stack = np.stack([tifffile.imread(raw_dir / s["file"]) for s in slices])
    return stack, np.array([s["z_um"] for s in slices], dtype=np.float64)


@contextmanager
def _recorded(instrument: Instrument, writer: RawWriter) -> Iterator[None]:
    """Records in ``writer`` why an acquisition stopped, reporting an emergency stop as the operator's reason."""
    try:
        yield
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


def _prepare(head: Instrument, spec: CaptureSettings, warn: Callable[[str], None]) -> tuple[float, list[str]]:
    """Reference the stage if needed, apply camera settings and light; returns the timeout for one frame, s, and the
    light channels switched on."""
    stage, config = head.stage, head.config
    if not stage.is_referenced():
        warn("the stage was not referenced; it was homed before the acquisition")
        stage.home(timeout_s=config.stage.home_timeout_s)
    settings = head.camera.configure(exposure_us=spec.exposure_us, gain_db=spec.gain_db)
    # A measurement in the dark measures nothing: without a `light` in the spec, the configured default.
    light = spec.light if spec.light is not None else config.light.default_intensity_pct
    head.light.apply(light)
    # The LEDs rise after being switched (the simulated ones with a 1 ms time constant): a frame taken at once,
    # before any move, would be dimmer than the rest.
    time.sleep(LIGHT_SETTLE_S)
    # A camera that cannot report its exposure (NaN) gets the configured timeout alone (it was a NaN timeout).
    timeout_s = config.camera.timeout_s + (settings.exposure_us * 1e-6 if math.isfinite(settings.exposure_us) else 0.0)
    return timeout_s, sorted(channel for channel, pct in light.items() if pct > 0)


def _check_light(head: Instrument, lit: list[str], where: str) -> None:
    """The channels the acquisition switched on are still on. The light is set once, before the first frame: a
    controller lost or power-cycled (it comes back dark) or switched off at its panel would otherwise leave the rest
    of the acquisition in the dark, its frames kept as if they measured something. A lost link raises the driver's
    :class:`~drivers.errors.ConnectionLost` / :class:`~drivers.errors.NotConnected` here."""
    state = head.light.state()
    dark = [channel for channel in lit if not state[channel].on]
    if dark:
        head.check_not_stopped()  # the software stop switches the light off: its reason is the job's
        raise DeviceError(f"light: channel {', '.join(dark)} went off {where} (switched off, or the controller "
                          "restarted)", device="light")


@contextmanager
def _camera_restored(head: Instrument, spec: CaptureSettings, warn: Callable[[str], None]) -> Iterator[None]:
    """Put back the exposure and gain that the job changes, however it ends: the operator's live view and the next
    job find the instrument as it was set, not as the last job left it. A setting the camera cannot report (NaN,
    e.g. a camera without ``ExposureTime``) is left alone."""
    before = head.camera.settings()
    changed = {name: getattr(before, name) for name in ("exposure_us", "gain_db")
               if getattr(spec, name) is not None and math.isfinite(getattr(before, name))}
    try:
        yield
    finally:
        if changed:
            try:
                head.camera.configure(**changed)
            except (DeviceError, ValueError) as exc:
                warn(f"the camera's settings from before the job were not restored: {exc}")


def _settle(head: Instrument, spec: CaptureSettings) -> None:
    if spec.settle_s is not None:
        time.sleep(spec.settle_s)
    else:
        head.settle()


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
    :class:`~drivers.errors.DeviceError`; the hardware is left safe (stage stopped, light off) and the camera's
    exposure and gain as they were before the job in every case, and ``writer`` records why the sweep stopped.
    """
    targets = z_positions(spec.z_um)
    with _recorded(instrument, writer), instrument.session(job_id) as head, _camera_restored(head, spec, warn):
        frame_timeout_s, lit = _prepare(head, spec, warn)
        move = head.start_move(targets[0])
        for index, z_target in enumerate(targets):
            if cancelled():
                raise JobCancelled(f"cancelled after {index} of {len(targets)} slices")
            head.check_not_stopped()
            move.wait()
            head.check_not_stopped()
            _settle(head, spec)
            frame = head.camera.grab(1, timeout_s=frame_timeout_s)[0]
            head.check_not_stopped()
            z_um = head.stage.position_um()
            # The next move runs while this frame is written and handed to processing.
            if index + 1 < len(targets):
                move = head.start_move(targets[index + 1])
            record = writer.add(index, z_target, z_um, frame)
            on_slice(record, frame.image)
            _check_light(head, lit, f"after slice {index + 1} of {len(targets)}")  # while the stage moves on
    return writer.slices


def acquire_frames(
    instrument: Instrument,
    job_id: str,
    spec: CaptureSettings,
    count: int,
    writer: RawWriter,
    cancelled: Callable[[], bool],
    warn: Callable[[str], None],
    *,
    z_um: float | None = None,
    interval_s: float = 0.0,
    on_frame: Callable[[int], None] = lambda index: None,
    scene: Callable[[], AbstractContextManager] = nullcontext,
) -> np.ndarray:
    """``count`` frames at one stage height (``z_um``, or where the stage is), each written to ``writer``.

    ``interval_s`` is waited between frames; ``scene`` is entered once the hardware is held and left before it is
    released (the simulated instrument uses it to put a white target under the lens). Returns the frames
    (count, H, W) in the camera's dtype. Raises as :func:`acquire_zsweep`.
    """
    frames = []
    with (_recorded(instrument, writer), instrument.session(job_id) as head, _camera_restored(head, spec, warn),
          scene()):
        frame_timeout_s, lit = _prepare(head, spec, warn)
        if z_um is not None:
            head.start_move(z_um).wait()
            head.check_not_stopped()
        _settle(head, spec)
        for index in range(count):
            if cancelled():
                raise JobCancelled(f"cancelled after {index} of {count} frames")
            if index and interval_s:
                time.sleep(interval_s)
            head.check_not_stopped()
            frame = head.camera.grab(1, timeout_s=frame_timeout_s)[0]
            head.check_not_stopped()
            position_um = head.stage.position_um()
            writer.add(index, position_um if z_um is None else z_um, position_um, frame)
            frames.append(frame.image)
            _check_light(head, lit, f"after frame {index + 1} of {count}")
            on_frame(index)
    return np.stack(frames)
