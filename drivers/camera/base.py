"""The camera protocol.

Settings use GenICam SFNC meanings with units in the names (``exposure_us``, ``gain_db``). A frame is a numpy array
that the camera no longer owns (buffers are copied out and requeued at once) plus the metadata a measurement needs
to be traceable: frame id, device timestamp, and the exposure that was actually applied.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from drivers.serial_link import Reconnectable

PixelFormat = Literal["Mono8", "Mono10", "Mono12", "Mono16"]
PIXEL_FORMATS: tuple[str, ...] = ("Mono8", "Mono10", "Mono12", "Mono16")
BIT_DEPTH = {"Mono8": 8, "Mono10": 10, "Mono12": 12, "Mono16": 16}
TriggerMode = Literal["free", "software"]


@dataclass(frozen=True)
class Roi:
    """Region of interest on the sensor, in sensor pixels."""

    offset_x: int
    offset_y: int
    width: int
    height: int


@dataclass(frozen=True)
class CameraSettings:
    exposure_us: float
    gain_db: float
    pixel_format: str
    roi: Roi
    trigger: TriggerMode = "software"

    def with_changes(self, **changes: object) -> "CameraSettings":
        return replace(self, **changes)


@dataclass(frozen=True)
class CameraInfo:
    vendor: str
    model: str
    serial: str
    device_id: str
    sensor_width: int
    sensor_height: int
    pixel_formats: tuple[str, ...]


@dataclass(frozen=True)
class Frame:
    """One image and where it came from.

    ``image`` is (H, W), uint8 for Mono8 and uint16 for deeper formats (values not rescaled: a Mono12 pixel is
    0..4095). ``timestamp_ns`` is the device clock; ``host_time_s`` the host's ``time.time()`` when the frame
    arrived.
    """

    image: np.ndarray
    frame_id: int
    timestamp_ns: int
    host_time_s: float
    exposure_us: float
    gain_db: float
    pixel_format: str
    extra: dict = field(default_factory=dict)

    def metadata(self) -> dict:
        """JSON-serialisable description of the frame (everything but the pixels)."""
        return {
            "frame_id": self.frame_id,
            "timestamp_ns": self.timestamp_ns,
            "host_time_s": self.host_time_s,
            "exposure_us": self.exposure_us,
            "gain_db": self.gain_db,
            "pixel_format": self.pixel_format,
            "height": int(self.image.shape[0]),
            "width": int(self.image.shape[1]),
            **self.extra,
        }


class Camera(Reconnectable, abc.ABC):
    """A camera that can be configured and asked for frames.

    Implementations: :class:`drivers.camera.genicam.GenicamCamera` (harvesters + a GenTL producer) and
    :class:`drivers.camera.simulated.SimulatedCamera` (renders the instrument simulator).

    ``connection()`` and ``reconnect(*, wait_for_backoff)`` are the stage's and the light's
    (:class:`~drivers.serial_link.Reconnectable`): the instrument finds a lost camera again between uses. A camera
    without a link to lose (the simulated one) is always connected.
    """

    @abc.abstractmethod
    def open(self) -> None: ...

    @abc.abstractmethod
    def close(self) -> None:
        """Stop acquisition and release the device. Idempotent."""

    def __enter__(self) -> "Camera":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @abc.abstractmethod
    def info(self) -> CameraInfo: ...

    @abc.abstractmethod
    def settings(self) -> CameraSettings:
        """The settings as the device reports them now (the applied values, not the requested ones)."""

    @abc.abstractmethod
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

        Raises ``ValueError`` for a value out of range and :class:`~drivers.errors.FeatureNotSupported` for a
        setting the device lacks. Changing the pixel format or ROI while acquiring stops and restarts acquisition.
        """

    @abc.abstractmethod
    def start(self) -> None:
        """Start acquisition in the configured trigger mode. Idempotent."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop acquisition. Idempotent; safe from another thread to abort a :meth:`grab`."""

    @abc.abstractmethod
    def is_acquiring(self) -> bool: ...

    @abc.abstractmethod
    def grab(self, n: int = 1, timeout_s: float | None = None) -> list[Frame]:
        """Acquire ``n`` frames (starting acquisition if needed; in software-trigger mode one trigger per frame).

        ``timeout_s`` is the longest wait for one frame; ``None`` uses the camera's configured timeout.

        Raises :class:`~drivers.errors.DeviceTimeout` naming how many of the ``n`` frames arrived when a frame does
        not come within ``timeout_s``, and :class:`~drivers.errors.ConnectionLost` when the device is gone.
        """
