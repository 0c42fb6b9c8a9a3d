"""The simulated camera: renders what the optics of :class:`drivers.sim.world.SimWorld` show, in real time.

It behaves like the GenICam backend on a real camera, so code written against one runs on the other:

- settings are checked at the door and quantised as a sensor would (exposure in whole row times, gain in 0.1 dB
  steps), and :meth:`SimulatedCamera.settings` reports the applied values;
- a frame takes at least its exposure plus the readout of its ROI's rows (global shutter, exposure and readout not
  overlapped); the stage height and the light are sampled at mid-exposure, as is the machine vibration;
- free-running frames follow a fixed frame clock, and :meth:`~SimulatedCamera.grab` returns only frames that
  complete after the call (like :class:`~drivers.camera.genicam.GenicamCamera`, which discards waiting buffers),
  then consecutive frames from :data:`NUM_BUFFERS` driver buffers. Frames are rendered when fetched, so a frame
  fetched late shows the stage where it is then: sweep a moving stage with software trigger;
  in software-trigger mode each frame is one trigger, exposed after a short trigger latency;
- frame ids are the sensor's frame counter (free-running frames nobody fetched still count, so ids jump between
  grabs); timestamps are the device clock in ns at the start of the exposure;
- every wait honours its timeout and :meth:`~SimulatedCamera.stop` from another thread ends a running grab.

Faults for tests (:meth:`~SimulatedCamera.inject_fault`): ``"disconnect"`` (every call raises
:class:`~drivers.errors.ConnectionLost` until :meth:`~SimulatedCamera.open` reconnects), ``"drop_frames"`` (the next
``count`` frames are lost in transfer: with software trigger the grab times out naming how many arrived; free
running shows a gap in the frame ids) and ``"stall"`` (the camera stops delivering until :meth:`clear_faults`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from drivers.camera.base import PIXEL_FORMATS, Camera, CameraInfo, CameraSettings, Frame, Roi, TriggerMode
from drivers.errors import ConnectionLost, DeviceError, DeviceTimeout, NotConnected

_DEVICE = "camera"
FAULTS = ("disconnect", "drop_frames", "stall")
EXPOSURE_RANGE_US = (10.0, 10_000_000.0)
GAIN_RANGE_DB = (0.0, 24.0)
GAIN_STEP_DB = 0.1
# Free-running frames wait in this many driver buffers; older ones are overwritten (and their ids skipped).
NUM_BUFFERS = 8


class SimulatedCamera(Camera):
    """A camera on the simulated instrument.

    Parameters
    ----------
    world
        The :class:`~drivers.sim.world.SimWorld` in front of the lens.
    z_source
        Current stage height in µm (e.g. ``stage.position_um``), read at each frame's mid-exposure.
    illumination
        Current light factor (1.0 = nominal), read at mid-exposure.
    line_time_us
        Readout time per sensor row; also the exposure increment.
    readout_overhead_us
        Fixed readout time per frame on top of the rows.
    trigger_latency_us
        Delay from a software trigger to the start of the exposure.
    timeout_s
        Default longest wait for one frame in :meth:`grab`.
    serial
        Reported serial number.
    """

    def __init__(
        self,
        world,
        z_source: Callable[[], float],
        illumination: Callable[[], float],
        *,
        line_time_us: float = 10.0,
        readout_overhead_us: float = 200.0,
        trigger_latency_us: float = 50.0,
        timeout_s: float = 5.0,
        serial: str = "SIM00001",
    ) -> None:
        for name, value in (("line_time_us", line_time_us), ("timeout_s", timeout_s)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: must be a positive number, got {value!r}")
        for name, value in (("readout_overhead_us", readout_overhead_us), ("trigger_latency_us", trigger_latency_us)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: must be >= 0, got {value!r}")
        self.world = world
        self.z_source = z_source
        self.illumination = illumination
        self.line_time_us = float(line_time_us)
        self.readout_overhead_us = float(readout_overhead_us)
        self.trigger_latency_us = float(trigger_latency_us)
        self.timeout_s = float(timeout_s)
        self.serial = serial
        self._settings = CameraSettings(
            exposure_us=self._quantise_exposure(2000.0), gain_db=0.0, pixel_format="Mono8",
            roi=Roi(0, 0, world.sensor_width, world.sensor_height), trigger="software")
        self._lock = threading.RLock()  # settings and state
        self._grab_lock = threading.Lock()  # one grab at a time
        self._changed = threading.Condition(self._lock)  # stop() or a fault wakes waiting grabs
        self._stops = 0  # a grab is aborted by any stop() issued after it began
        self._open = False
        self._lost = False
        self._stalled = False
        self._drop = 0
        self._acquiring = False
        self._t0_ns = time.monotonic_ns()
        self._free_start_ns = 0
        self._free_base_id = 0
        self._free_k = 0
        self._next_id = 0
        self._sensor_free_ns = 0

    def __repr__(self) -> str:
        return f"SimulatedCamera({self.serial!r}, {self.world.sensor_width}x{self.world.sensor_height})"

    # -- device clock and timing -----------------------------------------------------------------------------
    def device_time_ns(self) -> int:
        """The camera's clock (ns since the camera object was made), the base of frame timestamps."""
        return time.monotonic_ns() - self._t0_ns

    def readout_us(self, roi: Roi | None = None) -> float:
        roi = roi or self._settings.roi
        return roi.height * self.line_time_us + self.readout_overhead_us

    def frame_period_us(self) -> float:
        """Shortest time between frames at the current settings: exposure plus readout."""
        return self._settings.exposure_us + self.readout_us()

    def _quantise_exposure(self, exposure_us: float) -> float:
        return max(1, round(exposure_us / self.line_time_us)) * self.line_time_us

    # -- connection ------------------------------------------------------------------------------------------
    def open(self) -> None:
        """Connect; after a lost connection, reconnect with the settings in force before. Idempotent."""
        with self._lock:
            self._open = True
            self._lost = False
            self._acquiring = False

    def close(self) -> None:
        with self._lock:
            if not self._open:
                return
        self.stop()
        with self._lock:
            self._open = False

    def _require(self, command: str) -> None:
        if self._lost:
            raise ConnectionLost("simulated camera disconnected; call open() to reconnect", device=_DEVICE,
                                 command=command)
        if not self._open:
            raise NotConnected("the camera is not open", device=_DEVICE, command=command)

    # -- faults ----------------------------------------------------------------------------------------------
    def inject_fault(self, kind: str, count: int = 1) -> None:
        """Make the camera misbehave: ``"disconnect"``, ``"drop_frames"`` (the next ``count``) or ``"stall"``."""
        if kind not in FAULTS:
            raise ValueError(f"kind: expected one of {FAULTS}, got {kind!r}")
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"count: expected a whole number >= 1, got {count!r}")
        with self._lock:
            if kind == "disconnect":
                self._lost = True
                self._acquiring = False
                self._changed.notify_all()
            elif kind == "drop_frames":
                self._drop += count
            else:
                self._stalled = True

    def clear_faults(self) -> None:
        """End a stall and forget pending dropped frames (a disconnect ends with :meth:`open`)."""
        with self._lock:
            self._stalled = False
            self._drop = 0

    # -- description and settings ----------------------------------------------------------------------------
    def info(self) -> CameraInfo:
        with self._lock:
            self._require("info")
            kind = type(self.world.optics).__name__
            return CameraInfo(vendor="omm3d", model=f"simulated camera ({kind})", serial=self.serial,
                              device_id=f"sim:{self.serial}", sensor_width=self.world.sensor_width,
                              sensor_height=self.world.sensor_height, pixel_formats=PIXEL_FORMATS)

    def settings(self) -> CameraSettings:
        with self._lock:
            self._require("settings")
            return self._settings

    def configure(
        self,
        *,
        exposure_us: float | None = None,
        gain_db: float | None = None,
        pixel_format: str | None = None,
        roi: Roi | None = None,
        trigger: TriggerMode | None = None,
    ) -> CameraSettings:
        """Check every change, then apply them all (a rejected call changes nothing); returns the applied values.

        Exposure is rounded to whole row times (``line_time_us``), gain to 0.1 dB. Changing the pixel format, ROI
        or trigger while acquiring restarts acquisition.
        """
        changes: dict[str, object] = {}
        if exposure_us is not None:
            lo, hi = EXPOSURE_RANGE_US
            if not (isinstance(exposure_us, (int, float)) and math.isfinite(exposure_us) and lo <= exposure_us <= hi):
                raise ValueError(f"exposure_us: must be within [{lo}, {hi}] µs, got {exposure_us!r}")
            changes["exposure_us"] = self._quantise_exposure(float(exposure_us))
        if gain_db is not None:
            lo, hi = GAIN_RANGE_DB
            if not (isinstance(gain_db, (int, float)) and math.isfinite(gain_db) and lo <= gain_db <= hi):
                raise ValueError(f"gain_db: must be within [{lo}, {hi}] dB, got {gain_db!r}")
            changes["gain_db"] = round(round(float(gain_db) / GAIN_STEP_DB) * GAIN_STEP_DB, 6)
        if pixel_format is not None:
            if pixel_format not in PIXEL_FORMATS:
                raise ValueError(f"pixel_format: expected one of {PIXEL_FORMATS}, got {pixel_format!r}")
            changes["pixel_format"] = pixel_format
        if roi is not None:
            if not isinstance(roi, Roi):
                raise ValueError(f"roi: expected a Roi, got {roi!r}")
            try:
                self.world.check_roi(roi)
            except ValueError as exc:
                raise ValueError(f"roi: {exc}") from None
            changes["roi"] = roi
        if trigger is not None:
            if trigger not in ("free", "software"):
                raise ValueError(f"trigger: expected 'free' or 'software', got {trigger!r}")
            changes["trigger"] = trigger
        with self._lock:
            self._require("configure")
            restart = self._acquiring and any(k in changes for k in ("pixel_format", "roi", "trigger"))
        if restart:
            self.stop()
        with self._lock:
            self._settings = self._settings.with_changes(**changes)
            if restart or self._acquiring:  # a new frame period starts a new frame clock
                self._start_locked()
            return self._settings

    # -- acquisition -----------------------------------------------------------------------------------------
    def start(self) -> None:
        with self._lock:
            self._require("start")
            if not self._acquiring:
                self._start_locked()

    def _start_locked(self) -> None:
        now = self.device_time_ns()
        self._acquiring = True
        self._free_start_ns = max(now, self._sensor_free_ns)
        self._free_base_id = self._next_id
        self._free_k = -1

    def stop(self) -> None:
        """Stop acquisition; ends a grab running in another thread (it raises). Idempotent."""
        with self._lock:
            if not self._open:
                return
            self._stops += 1
            self._changed.notify_all()
        got = self._grab_lock.acquire(timeout=self.timeout_s)
        try:
            with self._lock:
                self._acquiring = False
            if not got:
                raise DeviceTimeout(f"a running grab did not end within {self.timeout_s} s", device=_DEVICE,
                                    command="stop")
        finally:
            if got:
                self._grab_lock.release()

    def is_acquiring(self) -> bool:
        with self._lock:
            return self._open and not self._lost and self._acquiring

    def grab(self, n: int = 1, timeout_s: float | None = None) -> list[Frame]:
        """Acquire ``n`` frames (starting acquisition if needed; in software-trigger mode one trigger per frame).

        ``timeout_s`` bounds the wait for each frame (default: the constructor's). Raises
        :class:`~drivers.errors.DeviceTimeout` naming how many of the ``n`` frames arrived when one does not come
        in time, :class:`~drivers.errors.ConnectionLost` when the camera is disconnected, and
        :class:`~drivers.errors.DeviceError` naming the count when :meth:`stop` aborts the grab.
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n: expected a whole number of frames >= 1, got {n!r}")
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s: must be > 0, got {timeout_s!r}")
        if not self._grab_lock.acquire(timeout=timeout_s):
            raise DeviceTimeout(f"another grab held the camera for {timeout_s} s", device=_DEVICE, command="grab")
        try:
            with self._lock:
                self._require("grab")
                if not self._acquiring:
                    self._start_locked()
                settings = self._settings
                stops = self._stops
            frames: list[Frame] = []
            first = True
            while len(frames) < n:
                frame = self._next_frame(settings, len(frames), n, timeout_s, first, stops)
                first = False
                if frame is not None:
                    frames.append(frame)
            return frames
        finally:
            self._grab_lock.release()

    def _next_frame(self, s: CameraSettings, i: int, n: int, timeout_s: float, first: bool,
                    stops: int) -> Frame | None:
        """One exposure and readout; ``None`` when the frame was dropped in free-running mode."""
        now = self.device_time_ns()
        deadline = now + int(timeout_s * 1e9)
        exposure_ns = int(s.exposure_us * 1e3)
        readout_ns = int(self.readout_us(s.roi) * 1e3)
        if s.trigger == "software":
            start = max(now + int(self.trigger_latency_us * 1e3), self._sensor_free_ns)
            frame_id = self._next_id
        else:
            period = exposure_ns + readout_ns
            if first:  # the first frame whose exposure starts after the call
                k = max(self._free_k + 1, -(-(now - self._free_start_ns) // period))
            else:  # the next buffered frame, unless the buffers have been overwritten since
                k = max(self._free_k + 1, (now - self._free_start_ns) // period - NUM_BUFFERS + 1)
            self._free_k = k
            start = self._free_start_ns + k * period
            frame_id = self._free_base_id + k
        end = start + exposure_ns + readout_ns
        self._wait_until(min(start + exposure_ns // 2, deadline), i, n, stops)
        with self._lock:
            stalled, dropped = self._stalled, self._drop > 0
            if dropped and not stalled:
                self._drop -= 1
        if stalled or end > deadline or (dropped and s.trigger == "software"):
            self._sensor_free_ns = min(end, deadline)
            self._next_id = frame_id + (0 if stalled else 1)
            self._wait_until(deadline, i, n, stops)
            raise DeviceTimeout(f"{i} of {n} frames arrived; frame {i + 1} did not come within {timeout_s} s",
                                device=_DEVICE, command="grab")
        z_um = float(self.z_source())
        light = float(self.illumination())
        self._sensor_free_ns = end
        self._next_id = frame_id + 1
        if dropped:
            return None
        rendered = self.world.render(z_um=z_um, illumination=light, exposure_us=s.exposure_us, gain_db=s.gain_db,
                                     pixel_format=s.pixel_format, roi=s.roi, t_s=(start + exposure_ns // 2) / 1e9)
        self._wait_until(end, i, n, stops)
        return Frame(
            image=rendered.image, frame_id=frame_id, timestamp_ns=start, host_time_s=time.time(),
            exposure_us=s.exposure_us, gain_db=s.gain_db, pixel_format=s.pixel_format,
            extra={"roi": [s.roi.offset_x, s.roi.offset_y, s.roi.width, s.roi.height],
                   "sim_z_um": z_um, "sim_illumination": light, "sim_offset_px": list(rendered.offset_px)},
        )

    def _wait_until(self, t_ns: int, i: int, n: int, stops: int) -> None:
        """Sleep until device time ``t_ns``, woken early (and raising) by a stop() or a disconnect."""
        with self._changed:
            while True:
                if self._lost:
                    raise ConnectionLost(f"simulated camera disconnected after {i} of {n} frames; call open() to "
                                         "reconnect", device=_DEVICE, command="grab")
                if self._stops != stops:
                    raise DeviceError(f"grab aborted by stop() after {i} of {n} frames", device=_DEVICE,
                                      command="grab")
                remaining = t_ns - self.device_time_ns()
                if remaining <= 0:
                    return
                self._changed.wait(remaining / 1e9)
