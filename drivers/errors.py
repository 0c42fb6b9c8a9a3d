"""Typed device errors.

Every failure a device can report is one of these, so the service can tell a timeout (retry, check cabling) from a
controller refusing a command (fix the request) from a feature the hardware lacks (fix the configuration).
"""

from __future__ import annotations


class DeviceError(RuntimeError):
    """Base class of all device failures.

    Parameters
    ----------
    message
        What went wrong, in words an operator can act on.
    device
        Which device: ``"camera"``, ``"stage"`` or ``"light"``.
    command
        The command or feature that failed, when there is one (``"MOV 1 0.100000"``, ``"ExposureTime"``).
    """

    def __init__(self, message: str, *, device: str = "", command: str = "") -> None:
        self.device = device
        self.command = command
        prefix = f"{device}: " if device else ""
        suffix = f" (command {command!r})" if command else ""
        super().__init__(f"{prefix}{message}{suffix}")


class DeviceTimeout(DeviceError):
    """The device did not answer, or did not reach the requested state, within the timeout."""


class ProtocolError(DeviceError):
    """The device answered something that does not follow its protocol (garbage, truncated line)."""


class ConnectionLost(DeviceError):
    """The link to the device is gone (cable pulled, socket closed, device removed). Reconnect to go on."""


class NotConnected(DeviceError):
    """A command was issued to a device that is not open."""


class ControllerError(DeviceError):
    """The controller refused a command and reported an error code.

    Parameters
    ----------
    code
        The controller's numeric error code (for the GCS stage, the value read with ``ERR?``); ``None`` when the
        protocol reports errors as text only.
    """

    def __init__(self, message: str, *, code: int | None = None, device: str = "", command: str = "") -> None:
        self.code = code
        super().__init__(message if code is None else f"error {code}: {message}", device=device, command=command)


class FeatureNotSupported(DeviceError):
    """The device lacks a feature that was asked for (for example a GenICam node the camera does not have)."""
