"""The line transport both serial drivers share: pyserial URL, deadlines, typed errors, one lock per exchange.

A driver holds :attr:`SerialLink.lock` around one request and its answer (or around a command and the ``ERR?``
that checks it), so a stop sent from another thread never reads an answer meant for someone else.

The link never reconnects by itself: a controller that vanished may have been power-cycled and lost its state
(referencing, set points), and a driver that silently carried on would hide that. After
:class:`~drivers.errors.ConnectionLost` the port is closed; ``close(); open()`` connects again.
"""

from __future__ import annotations

import threading
import time

import serial

try:
    from termios import error as _TermiosError
except ImportError:  # not POSIX
    _TermiosError = OSError

from drivers.errors import ConnectionLost, DeviceTimeout, NotConnected

# What a vanished port raises: pyserial's own error, the OS's, or (flushing a hung-up tty) termios'.
_PORT_ERRORS = (serial.SerialException, OSError, _TermiosError)
# How long one blocking read may wait before the deadline is checked again; short so a deadline is kept closely.
_POLL_S = 0.02


class SerialLink:
    """A pyserial port opened with :func:`serial.serial_for_url`, read against deadlines.

    Parameters
    ----------
    url
        Anything ``serial_for_url`` accepts: ``/dev/ttyUSB0``, a pty path, ``socket://127.0.0.1:50000``, ``loop://``.
    baudrate
        Line speed (ignored by ``socket://`` and ptys).
    timeout_s
        Longest wait for one complete answer, and for a write to drain.
    device
        Name used in error messages (``"stage"``, ``"light"``).
    """

    def __init__(self, url: str, *, baudrate: int, timeout_s: float, device: str) -> None:
        if not isinstance(url, str) or not url:
            raise ValueError(f"{device}: port must be a serial device path or pyserial URL, got {url!r}")
        if not isinstance(baudrate, int) or baudrate <= 0:
            raise ValueError(f"{device}: baudrate must be a positive integer, got {baudrate!r}")
        if not timeout_s > 0:
            raise ValueError(f"{device}: timeout_s must be positive, got {timeout_s!r}")
        self.url = url
        self.baudrate = baudrate
        self.timeout_s = float(timeout_s)
        self.device = device
        self.lock = threading.RLock()
        self._port: serial.SerialBase | None = None
        self._rx = bytearray()

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def open(self) -> None:
        """Open the port. Idempotent. ``ConnectionLost`` if the port cannot be opened."""
        with self.lock:
            if self._port is not None:
                return
            try:
                self._port = serial.serial_for_url(
                    self.url, baudrate=self.baudrate, timeout=_POLL_S, write_timeout=self.timeout_s
                )
            except ValueError as exc:
                raise ValueError(f"{self.device}: port {self.url!r} is not a usable pyserial URL: {exc}") from None
            except _PORT_ERRORS as exc:
                raise ConnectionLost(f"cannot open {self.url}: {exc}", device=self.device) from None
            self._rx.clear()

    def close(self) -> None:
        """Close the port. Idempotent; never raises."""
        with self.lock:
            port, self._port = self._port, None
            self._rx.clear()
            if port is not None:
                try:
                    port.close()
                except _PORT_ERRORS:
                    pass

    def _require(self, command: str) -> serial.SerialBase:
        if self._port is None:
            raise NotConnected(f"{self.url} is not open (call open(), or close() and open() after a fault)",
                               device=self.device, command=command)
        return self._port

    def _lost(self, exc: Exception, command: str) -> ConnectionLost:
        self.close()
        return ConnectionLost(f"link to {self.url} lost: {exc}", device=self.device, command=command)

    def send(self, payload: bytes, *, command: str) -> None:
        """Write ``payload``, discarding whatever unread input is left from an earlier, abandoned exchange.

        ``command`` names the request in errors.
        """
        with self.lock:
            port = self._require(command)
            try:
                # A late answer to a request that timed out would otherwise be read as the answer to this one.
                port.reset_input_buffer()
                self._rx.clear()
                port.write(payload)
                port.flush()
            except serial.SerialTimeoutException:
                raise DeviceTimeout(f"write not accepted within {self.timeout_s:g} s", device=self.device,
                                    command=command) from None
            except _PORT_ERRORS as exc:
                raise self._lost(exc, command) from None

    def read_line(self, deadline: float, *, command: str) -> bytes:
        """Read one line ending with LF (which is kept), waiting until ``deadline`` (``time.monotonic()``)."""
        with self.lock:
            port = self._require(command)
            while True:
                end = self._rx.find(b"\n")
                if end >= 0:
                    line = bytes(self._rx[: end + 1])
                    del self._rx[: end + 1]
                    return line
                if time.monotonic() >= deadline:
                    raise DeviceTimeout(f"no answer within {self.timeout_s:g} s", device=self.device,
                                        command=command)
                try:
                    chunk = port.read(max(1, port.in_waiting))
                except _PORT_ERRORS as exc:
                    raise self._lost(exc, command) from None
                self._rx.extend(chunk)

    def deadline(self) -> float:
        """The deadline of an answer to a request sent now."""
        return time.monotonic() + self.timeout_s
