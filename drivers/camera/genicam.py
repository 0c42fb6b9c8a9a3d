"""GenICam camera backend: any GenTL producer (``.cti``) through harvesters.

Features are addressed by their GenICam SFNC names (``ExposureTime``, ``Gain``, ``PixelFormat``, ``Width``/
``Height``/``OffsetX``/``OffsetY``, ``TriggerSelector``/``TriggerMode``/``TriggerSource``/``TriggerSoftware``,
``AcquisitionMode``). What happens when a camera lacks one:

- *setting* it raises :class:`~drivers.errors.FeatureNotSupported` naming the node (``ExposureTime``, ...);
- *reading* exposure or gain reports ``nan`` (in :meth:`GenicamCamera.settings` and in every
  :attr:`Frame.exposure_us` / :attr:`Frame.gain_db`): the camera applies some exposure, but cannot say which;
- a ROI offset of 0 on a camera without ``OffsetX``/``OffsetY`` is accepted (the image starts at the sensor
  origin, which is what 0 means); any other offset raises ``FeatureNotSupported``;
- without ``TriggerMode``/``TriggerSource=Software``/``TriggerSoftware`` the camera runs free; asking for
  ``trigger="software"`` raises ``FeatureNotSupported``.

A device that does not report buffer timestamps or frame ids gives ``-1`` for ``Frame.timestamp_ns`` /
``Frame.frame_id``.

One GenTL producer serves one process: a second ``Harvester`` on the same ``.cti`` sees no devices, and
``Harvester.update()`` destroys every image acquirer it created. All cameras on one ``.cti`` therefore share one
process-wide harvester (:func:`harvester_for`); anything else in the process that wants that producer must use it
too.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
import weakref
from dataclasses import dataclass

import numpy as np
from genicam import genapi, gentl
from harvesters.core import Harvester, ImageAcquirer

from drivers.camera.base import PIXEL_FORMATS, Camera, CameraInfo, CameraSettings, Frame, Roi, TriggerMode
from drivers.errors import (
    ConnectionLost,
    DeviceError,
    DeviceTimeout,
    FeatureNotSupported,
    NotConnected,
    ProtocolError,
)
from drivers.link import LinkState, Outage

_DEVICE = "camera"
# Slice of a frame wait: how quickly stop() from another thread ends a grab.
_POLL_S = 0.05
# A buffer already waiting in the output queue comes out at once; 1 ms tells "waiting" from "not yet there".
_DRAIN_S = 0.001
_GENICAM_ERRORS = (genapi.GenericException, gentl.GenericException)
_READABLE = (genapi.EAccessMode.RO, genapi.EAccessMode.RW)
_WRITABLE = (genapi.EAccessMode.WO, genapi.EAccessMode.RW)
_NEEDS_RESTART = ("pixel_format", "roi", "trigger")


def bundled_cti() -> str:
    """Path of ``viky.cti``, the simulated GenTL producer shipped in the ``genicam`` wheel.

    It offers three simulated cameras (serials ``"0"``, ``"1"``, ``"2"``) with Mono8, settable Width/Height and
    AcquisitionFrameRate, and no ExposureTime, Gain, trigger or offsets.
    """
    import genicam

    return os.path.join(os.path.dirname(genicam.__file__), "viky.cti")


@dataclass(frozen=True)
class GenicamDevice:
    """One entry of a producer's device list."""

    index: int
    serial: str
    device_id: str
    vendor: str
    model: str
    display_name: str


class _Producer:
    """The process-wide harvester of one ``.cti`` and the cameras that use it.

    The harvester is created when first needed and reset when the last camera closes, so that closing and
    reopening every camera re-enumerates the devices (a camera plugged back in is found again).
    """

    def __init__(self, cti: str) -> None:
        self.cti = cti
        self.harvester: Harvester | None = None
        self.cameras: weakref.WeakSet[GenicamCamera] = weakref.WeakSet()

    def _live_acquirers(self) -> bool:
        return any(cam._ia is not None and cam._ia.is_valid() for cam in self.cameras)

    def ensure(self) -> Harvester:
        """The harvester with a device list as fresh as can be had without breaking open cameras."""
        h = self.harvester
        if h is None or not h.files:  # never made, or reset underneath us (which destroyed every acquirer)
            h = self.harvester = Harvester()
            h.add_file(self.cti)
            h.update()
        elif not self._live_acquirers():
            h.update()  # destroys the acquirers it made; here every one of them is already dead
        if not h.device_info_list:
            raise DeviceError(f"the GenTL producer {self.cti} lists no devices (not a valid producer, no camera "
                              "attached, or another Harvester in this process holds it)", device=_DEVICE)
        return h

    def reset_if_unused(self) -> None:
        if not self.cameras and self.harvester is not None:
            self.harvester.reset()
            self.harvester = None

    @staticmethod
    def devices(h: Harvester) -> list[GenicamDevice]:
        return [GenicamDevice(index=i, serial=_info_str(d, "serial_number"), device_id=_info_str(d, "id_"),
                              vendor=_info_str(d, "vendor"), model=_info_str(d, "model"),
                              display_name=_info_str(d, "display_name"))
                for i, d in enumerate(h.device_info_list)]

    def connect(self, cam: "GenicamCamera", device: str) -> tuple[ImageAcquirer, GenicamDevice]:
        h = self.ensure()
        chosen = _select(self.devices(h), device, self.cti)
        previous = signal.getsignal(signal.SIGINT) if threading.current_thread() is threading.main_thread() else None
        try:
            ia = h.create(h.device_info_list[chosen.index])
        except gentl.ResourceInUseException as exc:
            raise DeviceError(f"device {_describe(chosen)} is in use (by another program, or by another camera "
                              "object in this process)", device=_DEVICE, command="open") from exc
        except _GENICAM_ERRORS as exc:
            raise DeviceError(f"cannot open device {_describe(chosen)}: {exc}", device=_DEVICE,
                              command="open") from exc
        finally:
            # harvesters installs a SIGINT handler that silently destroys the acquirer; Ctrl-C must stay a
            # KeyboardInterrupt so the CLI and the service shut down through their own cleanup.
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
        self.cameras.add(cam)
        return ia, chosen

    def disconnect(self, cam: "GenicamCamera", ia: ImageAcquirer) -> None:
        try:
            ia.destroy()
        except _GENICAM_ERRORS:
            pass  # a vanished device cannot be released more than it already is
        h = self.harvester
        if h is not None and ia in h.image_acquirers:
            h.image_acquirers.remove(ia)  # harvesters keeps destroyed acquirers otherwise
        self.cameras.discard(cam)
        self.reset_if_unused()


_PRODUCERS: dict[str, _Producer] = {}
_PRODUCERS_LOCK = threading.RLock()


def _producer(cti: str) -> _Producer:
    key = os.path.realpath(cti)
    if key not in _PRODUCERS:
        _PRODUCERS[key] = _Producer(key)
    return _PRODUCERS[key]


def harvester_for(cti: str) -> Harvester | None:
    """The process-wide harvester of ``cti``, or ``None`` while no camera on it is open."""
    with _PRODUCERS_LOCK:
        return _producer(cti).harvester


def enumerate_devices(cti: str) -> list[GenicamDevice]:
    """List the devices the producer ``cti`` offers (open or not).

    Raises ``ValueError`` when ``cti`` is not an existing file, :class:`~drivers.errors.DeviceError` when the
    producer lists no device.
    """
    _check_cti(cti)
    with _PRODUCERS_LOCK:
        producer = _producer(cti)
        try:
            return producer.devices(producer.ensure())
        finally:
            producer.reset_if_unused()


def _info_str(info, key: str) -> str:
    try:
        value = getattr(info, key)
    except _GENICAM_ERRORS:
        return ""
    return "" if value is None else str(value)


def _describe(dev: GenicamDevice) -> str:
    return f"#{dev.index} (serial {dev.serial!r}, id {dev.device_id!r})"


def _select(listing: list[GenicamDevice], device: str, cti: str) -> GenicamDevice:
    """Serial number first, then device id, then index: serials are what is printed on the camera."""
    for key in ("serial", "device_id"):
        matches = [d for d in listing if getattr(d, key) == device]
        if len(matches) > 1:
            raise DeviceError(f"device {device!r} matches several devices by {key}: "
                              f"{', '.join(_describe(d) for d in matches)}", device=_DEVICE, command="open")
        if matches:
            return matches[0]
    if device.isdigit() and int(device) < len(listing):
        return listing[int(device)]
    raise DeviceError(f"no device {device!r} (serial, id or index) on {cti}; it offers "
                      f"{', '.join(_describe(d) for d in listing)}", device=_DEVICE, command="open")


def _check_cti(cti: object) -> None:
    if not isinstance(cti, str) or not cti:
        raise ValueError(f"cti: expected the path of a GenTL producer (.cti), got {cti!r}")
    if not os.path.isfile(cti):
        raise ValueError(f"cti: no such file {cti!r}")


def _copy_image(data: np.ndarray, width: int, height: int, pixel_format: str) -> np.ndarray:
    """Copy a buffer's pixels into an (H, W) array the camera no longer owns.

    Mono8 gives uint8; Mono10/12/16 give uint16 with the values as sent (not rescaled). Raises
    :class:`~drivers.errors.ProtocolError` for any other format, or a buffer whose size does not match.
    """
    if pixel_format not in PIXEL_FORMATS:
        raise ProtocolError(f"buffer has pixel format {pixel_format!r}; expected one of {', '.join(PIXEL_FORMATS)}",
                            device=_DEVICE, command="grab")
    dtype = np.uint8 if pixel_format == "Mono8" else np.uint16
    if data.dtype != dtype or data.size != width * height:
        raise ProtocolError(f"{pixel_format} buffer of {data.size} {data.dtype} values for {width}x{height} pixels",
                            device=_DEVICE, command="grab")
    return np.array(data, copy=True).reshape(height, width)


def _check_number(field: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{field}: expected a finite number, got {value!r}")
    return float(value)


class GenicamCamera(Camera):
    """A GenICam camera behind a GenTL producer.

    Parameters
    ----------
    cti
        Path of the vendor's GenTL producer (``.cti``); :func:`bundled_cti` gives the simulated one.
    device
        Which camera: its serial number, else its device id, else its index in the producer's device list (in
        that order of precedence: a serial ``"1"`` wins over index 1).
    timeout_s
        Default longest wait for one frame in :meth:`grab`, and longest wait for a running grab to end in
        :meth:`stop`.

    Notes
    -----
    :meth:`open` puts the camera in a known state: ``AcquisitionMode=Continuous`` where writable, a Mono pixel
    format (Mono8 if the current one is not Mono), and software trigger if the camera has one, free-running
    otherwise. When the device is lost, calls raise :class:`~drivers.errors.ConnectionLost`; :meth:`reconnect`
    (with the serial links' back-off, :class:`drivers.link.Outage`) or :meth:`open` connects again and reapplies
    the settings in force before the loss. The camera never reconnects by itself in the middle of a call.

    In free-running mode :meth:`grab` first discards frames that were already waiting, so each frame it
    returns was completed after the call.
    """

    def __init__(self, cti: str, *, device: str = "0", timeout_s: float = 5.0) -> None:
        _check_cti(cti)
        if not isinstance(device, str) or not device:
            raise ValueError(f"device: expected a serial number, device id or index, got {device!r}")
        if _check_number("timeout_s", timeout_s) <= 0:
            raise ValueError(f"timeout_s: must be > 0, got {timeout_s!r}")
        self.cti = cti
        self.device = device
        self.timeout_s = float(timeout_s)
        self._ia: ImageAcquirer | None = None
        self._nm = None
        self._dev: GenicamDevice | None = None
        self._info: CameraInfo | None = None
        self._lost = False
        self._outage = Outage(_DEVICE)
        # The settings in force, reapplied by a reconnection; None before the first open and after close().
        self._applied: CameraSettings | None = None
        self._lock = threading.RLock()
        self._abort = threading.Event()

    def __repr__(self) -> str:
        return f"GenicamCamera({self.cti!r}, device={self.device!r})"

    # -- connection ------------------------------------------------------------------------------------------
    def open(self) -> None:
        """Connect (idempotent), or connect again after a loss; an open by hand ends an outage unlogged."""
        with self._lock:
            self._connect()
            self._outage.clear()

    def _connect(self) -> None:
        if self._ia is not None and not self._lost and self._ia.is_valid():
            return
        restore = self._applied
        self._release()
        with _PRODUCERS_LOCK:
            producer = _producer(self.cti)
            try:
                self._ia, self._dev = producer.connect(self, self.device)
            except BaseException:
                producer.reset_if_unused()
                raise
        self._nm = self._ia.remote_device.node_map
        try:
            self._info = self._read_info()
            self._normalise()
            if restore is not None:
                self._configure(exposure_us=None if math.isnan(restore.exposure_us) else restore.exposure_us,
                                gain_db=None if math.isnan(restore.gain_db) else restore.gain_db,
                                pixel_format=restore.pixel_format, roi=restore.roi, trigger=restore.trigger)
            self._applied = self._settings()
        except BaseException:
            self._release()
            raise

    def close(self) -> None:
        try:
            self.stop()
        except DeviceError:
            pass  # closing must release the device even when it no longer answers
        with self._lock:
            self._release()
            self._applied = None
            self._outage.clear()  # a closed camera is not lost

    def _release(self) -> None:
        if self._ia is not None:
            with _PRODUCERS_LOCK:
                _producer(self.cti).disconnect(self, self._ia)
        self._ia = self._nm = None
        self._lost = False

    def connection(self) -> LinkState:
        """Connected, or lost since when, how often tried and when next (:class:`~drivers.link.LinkState`).

        Takes no lock (a status read must not wait for a running grab); an acquirer found dead here is a loss.
        """
        ia = self._ia
        if ia is not None and (self._lost or not ia.is_valid()):
            self._found_lost("image acquirer no longer valid", "connection")
        if self._outage.active:
            return self._outage.state()
        return LinkState(connected=ia is not None, error="" if ia is not None else "not open")

    def reconnect(self, *, wait_for_backoff: bool = False) -> None:
        """Connect the lost device again and reapply the settings in force before the loss; nothing to do while
        connected.

        ``wait_for_backoff`` and the errors are :meth:`drivers.link.Outage.attempt`'s (the serial links' rule):
        ``ConnectionLost`` naming why the attempt failed; :class:`~drivers.errors.NotConnected` for a camera that
        was never opened or was closed (``open()`` it).
        """
        with self._lock:
            if self.connection().connected:
                return
            if not self._outage.active:
                raise NotConnected("camera is not open; call open()", device=_DEVICE, command="reconnect")
            self._outage.attempt(self._connect, wait_for_backoff=wait_for_backoff)

    def _require(self, what: str) -> ImageAcquirer:
        if self._ia is None:
            if self._outage.active:  # a reconnection attempt failed
                raise NotConnected(f"{self._outage.message()} and not reconnected yet ({self._outage.error})",
                                   device=_DEVICE, command=what)
            raise NotConnected("camera is not open; call open()", device=_DEVICE, command=what)
        if self._lost or not self._ia.is_valid():
            raise self._lost_error(what)
        return self._ia

    def _lost_error(self, what: str, progress: str = "", cause: object = None) -> ConnectionLost:
        self._lost = True
        because = f" ({cause})" if cause else ""
        self._found_lost(cause or "image acquirer no longer valid", what)
        return ConnectionLost(f"device {self._name()} is gone{progress}; reconnect() or open() connects it "
                              f"again{because}", device=_DEVICE, command=what)

    def _found_lost(self, cause: object, what: str) -> None:
        # Only a camera that was open is lost: a failure inside the first open() is that call's own failure.
        if self._applied is not None:
            self._outage.begin(f"device {self._name()}", cause, what)

    def _name(self) -> str:
        return _describe(self._dev) if self._dev else repr(self.device)

    def _device_gone(self) -> bool:
        ia = self._ia
        if self._lost or ia is None or not ia.is_valid():
            return True
        try:
            _ = ia.device.module.access_status
            width = self._nm.get_node("Width")
            width.node.invalidate_node()  # a cached value would answer for a camera that is not there
            _ = width.value
        except _GENICAM_ERRORS:
            return True
        return False

    def _fault(self, what: str, exc: Exception, progress: str = "") -> DeviceError:
        """The typed error for a GenICam exception: ConnectionLost if the device is gone, else DeviceError."""
        if self._device_gone():
            return self._lost_error(what, progress, exc)
        return DeviceError(f"{what} failed{progress}: {exc}", device=_DEVICE, command=what)

    # -- nodes -----------------------------------------------------------------------------------------------
    def _node(self, name: str):
        """The node, or ``None`` when the camera lacks it (absent, or not implemented in the current state)."""
        if not self._nm.has_node(name):
            return None
        node = self._nm.get_node(name)
        return None if node.get_access_mode() in (genapi.EAccessMode.NI, genapi.EAccessMode.NA) else node

    def _need(self, name: str, *, write: bool = False):
        node = self._node(name)
        if node is None:
            raise FeatureNotSupported(f"this camera has no {name}", device=_DEVICE, command=name)
        if node.get_access_mode() not in (_WRITABLE if write else _READABLE):
            raise FeatureNotSupported(f"{name} is not {'writable' if write else 'readable'} on this camera",
                                      device=_DEVICE, command=name)
        return node

    def _read(self, name: str):
        node = self._need(name)
        try:
            return node.value
        except _GENICAM_ERRORS as exc:
            raise self._fault(f"read {name}", exc) from exc

    def _read_or(self, name: str, default):
        node = self._node(name)
        if node is None or node.get_access_mode() not in _READABLE:
            return default
        return self._read(name)

    def _write(self, name: str, value: object) -> None:
        node = self._need(name, write=True)
        try:
            if isinstance(node, genapi.ICommand):
                node.execute()
            else:
                node.value = value
        except _GENICAM_ERRORS as exc:
            raise self._fault(f"{name} = {value!r}", exc) from exc

    @staticmethod
    def _symbols(node) -> list[str]:
        return [e.symbolic for e in node.entries
                if e.get_access_mode() not in (genapi.EAccessMode.NI, genapi.EAccessMode.NA)]

    def _check_value(self, field: str, node, value: object) -> object:
        """``value`` checked against what the node allows (range and increment, or the offered entries)."""
        name = node.node.name
        if isinstance(node, genapi.IEnumeration):
            offered = self._symbols(node)
            if value not in offered:
                raise ValueError(f"{field}: {value!r} is not offered by {name}; it offers {', '.join(offered)}")
            return value
        if isinstance(node, genapi.IBoolean):
            if not isinstance(value, bool):
                raise ValueError(f"{field}: {name} takes True or False, got {value!r}")
            return value
        if isinstance(node, genapi.IString):
            if not isinstance(value, str):
                raise ValueError(f"{field}: {name} takes a string, got {value!r}")
            return value
        if not isinstance(node, (genapi.IInteger, genapi.IFloat)):
            raise ValueError(f"{field}: {name} is a {type(node).__name__}, not a value that can be set")
        number = _check_number(field, value)
        lo, hi = node.min, node.max
        if not lo <= number <= hi:
            raise ValueError(f"{field}: {value!r} is outside the allowed range {lo}..{hi} ({name})")
        if isinstance(node, genapi.IFloat):
            return number  # a float increment only says how finely the camera resolves it; it rounds itself
        if number != int(number) or (int(number) - lo) % node.inc:
            raise ValueError(f"{field}: {value!r} is not {lo} plus a whole multiple of {node.inc} ({name})")
        return int(number)

    def feature(self, name: str):
        """Read any node by name (a vendor feature such as ``AcquisitionFrameRate``).

        Raises :class:`~drivers.errors.FeatureNotSupported` when the camera lacks it.
        """
        with self._lock:
            self._require(f"read {name}")
            return self._read(name)

    def set_feature(self, name: str, value: object) -> object:
        """Write any integer, float, enumeration, boolean or string node by name and return what it reads back.

        Raises ``ValueError`` naming the node and its range (or entries) for a value it does not accept, and
        :class:`~drivers.errors.FeatureNotSupported` when the camera lacks it or it is not writable.
        """
        with self._lock:
            self._require(f"write {name}")
            node = self._need(name, write=True)
            self._write(name, self._check_value(name, node, value))
            return self._read_or(name, value)

    # -- state -----------------------------------------------------------------------------------------------
    def _offered_formats(self) -> tuple[str, ...]:
        node = self._node("PixelFormat")
        offered = self._symbols(node) if node is not None else []
        return tuple(f for f in PIXEL_FORMATS if f in offered)

    def _software_trigger_missing(self) -> str | None:
        """The first node software triggering needs that the camera lacks, or ``None`` if it has them all."""
        for name in ("TriggerMode", "TriggerSource", "TriggerSoftware"):
            if self._node(name) is None:
                return name
        if "Software" not in self._symbols(self._node("TriggerSource")):
            return "TriggerSource=Software"
        selector = self._node("TriggerSelector")
        if selector is not None and "FrameStart" not in self._symbols(selector):
            return "TriggerSelector=FrameStart"
        return None

    def _read_info(self) -> CameraInfo:
        offset_x, offset_y = self._read_or("OffsetX", 0), self._read_or("OffsetY", 0)
        # WidthMax does not shrink with the offset; Width's maximum does.
        width = self._read_or("WidthMax", None) or self._need("Width").max + offset_x
        height = self._read_or("HeightMax", None) or self._need("Height").max + offset_y
        dev = self._dev
        return CameraInfo(vendor=dev.vendor, model=dev.model, serial=dev.serial, device_id=dev.device_id,
                          sensor_width=int(width), sensor_height=int(height), pixel_formats=self._offered_formats())

    def _normalise(self) -> None:
        mode = self._node("AcquisitionMode")
        if mode is not None and mode.get_access_mode() in _WRITABLE and "Continuous" in self._symbols(mode):
            self._write("AcquisitionMode", "Continuous")
        offered = self._info.pixel_formats
        if not offered:
            node = self._node("PixelFormat")
            raise FeatureNotSupported(f"this camera offers none of {', '.join(PIXEL_FORMATS)}; PixelFormat offers "
                                      f"{', '.join(self._symbols(node)) if node is not None else 'nothing'}",
                                      device=_DEVICE, command="PixelFormat")
        if self._read("PixelFormat") not in offered:
            self._write("PixelFormat", offered[0])
        self._configure(trigger="free" if self._software_trigger_missing() else "software")

    def info(self) -> CameraInfo:
        with self._lock:
            self._require("info")
            return self._info

    def settings(self) -> CameraSettings:
        with self._lock:
            self._require("settings")
            return self._settings()

    def _settings(self) -> CameraSettings:
        triggered = (self._read_or("TriggerMode", "Off") == "On"
                     and self._read_or("TriggerSource", "") == "Software")
        return CameraSettings(
            exposure_us=float(self._read_or("ExposureTime", math.nan)),
            gain_db=float(self._read_or("Gain", math.nan)),
            pixel_format=str(self._read("PixelFormat")),
            roi=Roi(offset_x=int(self._read_or("OffsetX", 0)), offset_y=int(self._read_or("OffsetY", 0)),
                    width=int(self._read("Width")), height=int(self._read("Height"))),
            trigger="software" if triggered else "free",
        )

    def configure(
        self,
        *,
        exposure_us: float | None = None,
        gain_db: float | None = None,
        pixel_format: str | None = None,
        roi: Roi | None = None,
        trigger: TriggerMode | None = None,
    ) -> CameraSettings:
        """Change the given settings (``None`` keeps one) and return what the device applied.

        Every value is checked against the camera (ranges and increments read from its nodes) before anything
        is written, so a rejected call changes nothing. Raises ``ValueError`` naming the field and what the
        camera allows, and :class:`~drivers.errors.FeatureNotSupported` naming the node the camera lacks.
        Changing the pixel format, ROI or trigger while acquiring stops and restarts acquisition.
        """
        with self._lock:
            self._require("configure")
            self._configure(exposure_us=exposure_us, gain_db=gain_db, pixel_format=pixel_format, roi=roi,
                            trigger=trigger)
            self._applied = self._settings()
            return self._applied

    def _configure(self, **changes: object) -> None:
        writes = self._plan(**changes)
        restart = self._ia.is_acquiring() and any(changes.get(k) is not None for k in _NEEDS_RESTART)
        if restart:
            self._acquire(False)
        try:
            for name, value in writes:
                self._write(name, value)
        finally:
            if restart:
                self._acquire(True)

    def _plan(self, *, exposure_us=None, gain_db=None, pixel_format=None, roi=None, trigger=None):
        """The node writes, in order, that apply the changes; raises before any write if one is not possible."""
        writes: list[tuple[str, object]] = []
        for field, value, name in (("exposure_us", exposure_us, "ExposureTime"), ("gain_db", gain_db, "Gain")):
            if value is not None:
                node = self._need(name, write=True)
                writes.append((name, self._check_value(field, node, value)))
        if pixel_format is not None:
            offered = self._info.pixel_formats
            if pixel_format not in offered:
                raise ValueError(f"pixel_format: {pixel_format!r} is not offered by this camera; it offers "
                                 f"{', '.join(offered)}")
            writes.append(("PixelFormat", pixel_format))
        if roi is not None:
            writes += self._plan_roi(roi)
        if trigger is not None:
            writes += self._plan_trigger(trigger)
        return writes

    def _plan_roi(self, roi: Roi) -> list[tuple[str, object]]:
        if not isinstance(roi, Roi):
            raise ValueError(f"roi: expected a Roi, got {roi!r}")
        info = self._info
        writes: list[tuple[str, object]] = []
        offsets = []
        for field, value, name, size_field, size, sensor in (
                ("roi.offset_x", roi.offset_x, "OffsetX", "roi.width", roi.width, info.sensor_width),
                ("roi.offset_y", roi.offset_y, "OffsetY", "roi.height", roi.height, info.sensor_height)):
            node = self._node(name)
            if node is None and value != 0:
                raise FeatureNotSupported(f"this camera has no {name}; {field} must be 0", device=_DEVICE,
                                          command=name)
            size_node = self._need("Width" if name == "OffsetX" else "Height", write=True)
            lo, inc = size_node.min, size_node.inc
            if not isinstance(size, int) or not lo <= size <= sensor or (size - lo) % inc:
                raise ValueError(f"{size_field}: {size!r} is outside the allowed range {lo}..{sensor} in steps of "
                                 f"{inc} ({size_node.node.name})")
            if node is not None:
                if not isinstance(value, int) or value < 0 or value + size > sensor or value % node.inc:
                    raise ValueError(f"{field}: {value!r} is outside the allowed range 0..{sensor - size} in steps "
                                     f"of {node.inc} for {size_field} {size} ({name})")
                # The offset first goes to 0 so that the new size fits whatever the old offset was.
                writes.append((name, 0))
                offsets.append((name, value))
        writes += [("Width", roi.width), ("Height", roi.height)] + offsets
        return writes

    def _plan_trigger(self, trigger: str) -> list[tuple[str, object]]:
        if trigger not in ("free", "software"):
            raise ValueError(f"trigger: expected 'free' or 'software', got {trigger!r}")
        selector = [("TriggerSelector", "FrameStart")] if self._node("TriggerSelector") is not None else []
        if trigger == "software":
            missing = self._software_trigger_missing()
            if missing:
                raise FeatureNotSupported(f"software trigger needs TriggerMode, TriggerSource=Software and "
                                          f"TriggerSoftware; this camera lacks {missing}", device=_DEVICE,
                                          command=missing.split("=")[0])
            return selector + [("TriggerMode", "On"), ("TriggerSource", "Software")]
        if self._node("TriggerMode") is None:
            return []  # a camera without triggers runs free: nothing to switch off
        if selector and "FrameStart" not in self._symbols(self._node("TriggerSelector")):
            return []
        return selector + [("TriggerMode", "Off")]

    # -- acquisition -----------------------------------------------------------------------------------------
    def _acquire(self, run: bool) -> None:
        try:
            self._ia.start() if run else self._ia.stop()
        except _GENICAM_ERRORS as exc:
            raise self._fault("AcquisitionStart" if run else "AcquisitionStop", exc) from exc

    def start(self) -> None:
        with self._lock:
            if not self._require("start").is_acquiring():
                self._acquire(True)

    def stop(self) -> None:
        self._abort.set()
        if not self._lock.acquire(timeout=self.timeout_s):
            # The abort stays pending: the running grab sees it at its next poll.
            raise DeviceTimeout(f"a running grab did not end within {self.timeout_s} s", device=_DEVICE,
                                command="stop")
        try:
            ia = self._ia
            if ia is not None and not self._lost and ia.is_valid() and ia.is_acquiring():
                self._acquire(False)
        finally:
            self._abort.clear()
            self._lock.release()

    def is_acquiring(self) -> bool:
        ia = self._ia
        return ia is not None and not self._lost and ia.is_valid() and ia.is_acquiring()

    def grab(self, n: int = 1, timeout_s: float | None = None) -> list[Frame]:
        """Acquire ``n`` frames (starting acquisition if needed; in software-trigger mode one trigger per frame).

        ``timeout_s`` bounds the wait for each frame (default: the constructor's ``timeout_s``). Raises
        :class:`~drivers.errors.DeviceTimeout` naming how many of the ``n`` frames arrived when one does not come
        in time, :class:`~drivers.errors.ConnectionLost` when the device is gone, and
        :class:`~drivers.errors.DeviceError` naming the count when :meth:`stop` aborts the grab.
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n: expected a whole number of frames >= 1, got {n!r}")
        timeout_s = self.timeout_s if timeout_s is None else _check_number("timeout_s", timeout_s)
        if timeout_s <= 0:
            raise ValueError(f"timeout_s: must be > 0, got {timeout_s!r}")
        with self._lock:
            ia = self._require("grab")
            if not ia.is_acquiring():
                self._acquire(True)
            # Read once: nothing can change them while this grab holds the camera.
            exposure_us = float(self._read_or("ExposureTime", math.nan))
            gain_db = float(self._read_or("Gain", math.nan))
            software = self._applied.trigger == "software"
            self._drain(ia)
            frames: list[Frame] = []
            for i in range(n):
                if software:
                    self._write("TriggerSoftware", None)
                frames.append(self._next_frame(ia, i, n, timeout_s, exposure_us, gain_db))
            return frames

    def _drain(self, ia: ImageAcquirer) -> None:
        """Requeue frames that were waiting before the grab: they show the scene as it was, not as it is."""
        for _ in range(ia.num_buffers + 1):  # bounded: a fast camera refills the queue while we empty it
            try:
                buffer = ia.try_fetch(timeout=_DRAIN_S)
            except _GENICAM_ERRORS as exc:
                raise self._fault("grab", exc) from exc
            if buffer is None:
                return
            buffer.queue()

    def _next_frame(self, ia: ImageAcquirer, i: int, n: int, timeout_s: float, exposure_us: float,
                    gain_db: float) -> Frame:
        progress = f" after {i} of {n} frames"
        deadline = time.monotonic() + timeout_s
        while True:
            if self._abort.is_set():
                raise DeviceError(f"grab aborted by stop(){progress}", device=_DEVICE, command="grab")
            if not ia.is_valid():
                raise self._lost_error("grab", progress)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                if self._device_gone():
                    raise self._lost_error("grab", progress)
                raise DeviceTimeout(f"{i} of {n} frames arrived; frame {i + 1} did not come within {timeout_s} s",
                                    device=_DEVICE, command="grab")
            try:
                buffer = ia.try_fetch(timeout=min(_POLL_S, remaining))
            except _GENICAM_ERRORS as exc:
                raise self._fault("grab", exc, progress) from exc
            if buffer is None:
                continue
            host_time_s = time.time()
            with buffer:  # requeued on leaving the block: copy out and go
                components = buffer.payload.components if buffer.payload is not None else []
                if not components:
                    raise ProtocolError(f"buffer carries no image (payload type {buffer.payload_type})",
                                        device=_DEVICE, command="grab")
                component = components[0]
                pixel_format = component.data_format
                image = _copy_image(component.data, component.width, component.height, pixel_format)
                frame_id, timestamp_ns = _buffer_ids(buffer.module, ia)
            return Frame(image=image, frame_id=frame_id, timestamp_ns=timestamp_ns, host_time_s=host_time_s,
                         exposure_us=exposure_us, gain_db=gain_db, pixel_format=pixel_format,
                         extra={"camera_serial": self._dev.serial})


def _buffer_ids(raw: gentl.Buffer, ia: ImageAcquirer) -> tuple[int, int]:
    """Frame id and device timestamp in ns of a GenTL buffer; ``-1`` for what the producer does not report."""
    try:
        frame_id = int(raw.frame_id)
    except _GENICAM_ERRORS:
        frame_id = -1
    try:
        timestamp_ns = int(raw.timestamp_ns)
    except _GENICAM_ERRORS:
        try:
            timestamp_ns = int(round(raw.timestamp * 1e9 / ia.device.module.timestamp_frequency))
        except _GENICAM_ERRORS:
            timestamp_ns = -1
    return frame_id, timestamp_ns
