"""The line transport both serial drivers share: pyserial URL, deadlines, typed errors, one lock per exchange.

A driver holds :attr:`SerialLink.lock` around one request and its answer (or around a command and the ``ERR?``
that checks it), so a stop sent from another thread never reads an answer meant for someone else.

After :class:`~drivers.errors.ConnectionLost` the port is closed and the link is *lost*: every command raises
:class:`~drivers.errors.NotConnected` at once, saying since when and why, until :meth:`SerialLink.reconnect` connects again. The link never reconnects in the middle
of a command by itself: a controller that vanished may have been power-cycled and lost its state (referencing, set
points), and a job that silently carried on would hide that. Its owner (:class:`drivers.instrument.Instrument`)
reconnects between uses: when a job or command starts, when the status is read (with a bounded back-off, so a
dead controller is not hammered), or when the operator asks. A reconnection repeats the driver's handshake (the
``handshake`` given to the link), which re-reads what the driver learned at ``open()``. The outage, its back-off
and its two log lines (when it starts, when it ends) are :class:`drivers.link.Outage`'s, the camera's rule too.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import serial

try:
    from termios import error as _TermiosError
except ImportError:  # not POSIX
    _TermiosError = OSError

from drivers.errors import ConnectionLost, DeviceTimeout, NotConnected
from drivers.link import CONNECTED, LinkState, Outage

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
    handshake
        Called, holding :attr:`lock`, each time the port has been opened (by :meth:`open` and by
        :meth:`reconnect`): the driver proves the controller answers and reads what it needs. If it raises, the port
        is closed again.
    """

    def __init__(self, url: str, *, baudrate: int, timeout_s: float, device: str,
                 handshake: Callable[[], None] | None = None) -> None:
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
        self._handshake = handshake
        self._port: serial.SerialBase | None = None
        self._rx = bytearray()
        self._opened = False  # open() succeeded and close() was not called since: a closed port is then a loss
        self._outage = Outage(device)

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def open(self) -> None:
        """Open the port and run the handshake. Idempotent. ``ConnectionLost`` if the port cannot be opened."""
        with self.lock:
            if self._port is not None:
                return
            self._connect()
            self._opened = True
            self._outage.clear()

    def _connect(self) -> None:
        try:
            self._port = serial.serial_for_url(
                self.url, baudrate=self.baudrate, timeout=_POLL_S, write_timeout=self.timeout_s
            )
        except ValueError as exc:
            raise ValueError(f"{self.device}: port {self.url!r} is not a usable pyserial URL: {exc}") from None
        except _PORT_ERRORS as exc:
            raise ConnectionLost(f"cannot open {self.url}: {exc}", device=self.device) from None
        self._rx.clear()
        if self._handshake is not None:
            try:
                self._handshake()
            except BaseException:
                self._close_port()
                raise

    def close(self) -> None:
        """Close the port (and forget an outage: a closed link is not lost). Idempotent; never raises."""
        with self.lock:
            self._opened = False
            self._outage.clear()
            self._close_port()

    def _close_port(self) -> None:
        port, self._port = self._port, None
        self._rx.clear()
        if port is not None:
            try:
                port.close()
            except _PORT_ERRORS:
                pass

    def state(self) -> LinkState:
        """Connected, or lost since when, how often tried and when next (see :class:`~drivers.link.LinkState`)."""
        with self.lock:
            if not self._outage.active:
                return LinkState(connected=self._port is not None, error="" if self._opened else "not open")
            return self._outage.state()

    def reconnect(self, *, wait_for_backoff: bool = False) -> None:
        """Open the lost port again and repeat the handshake; nothing to do while connected.

        With ``wait_for_backoff`` (a status read) an attempt is made only once the back-off since the last failed
        one has passed (:meth:`drivers.link.Outage.attempt`); without it (a job, a command, the operator) the
        attempt is made now. Raises ``ConnectionLost`` naming why the attempt failed, and
        :class:`~drivers.errors.NotConnected` for a link that was never opened or was closed (``open()`` it).
        """
        with self.lock:
            if self._port is not None:
                return
            if not self._outage.active:
                raise NotConnected(f"{self.url} is not open", device=self.device, command="reconnect")
            self._outage.attempt(self._connect, wait_for_backoff=wait_for_backoff)

    def _require(self, command: str) -> serial.SerialBase:
        if self._port is not None:
            return self._port
        if self._outage.active:
            raise NotConnected(f"{self._outage.message()} and not reconnected yet ({self._outage.error})",
                               device=self.device, command=command)
        raise NotConnected(f"{self.url} is not open (call open())", device=self.device, command=command)

    def _lost(self, exc: Exception, command: str) -> ConnectionLost:
        self._close_port()
        # A failure inside open()'s handshake is that call's failure, not an outage (inside reconnect()'s, the
        # outage goes on).
        if self._opened:
            self._outage.begin(self.url, exc, command)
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


class Reconnectable:
    """What :class:`drivers.instrument.Instrument` asks of a device about its link: a driver that talks through a
    :class:`SerialLink` keeps it in ``_link``; an in-process device has none and is always connected; a device with
    another kind of link (the GenICam camera) overrides both methods."""

    _link: SerialLink | None = None

    def connection(self) -> LinkState:
        """Whether the link to the device is up, or since when it is lost (:class:`~drivers.link.LinkState`)."""
        return CONNECTED if self._link is None else self._link.state()

    def reconnect(self, *, wait_for_backoff: bool = False) -> None:
        """Connect again after the link was lost (:meth:`SerialLink.reconnect`)."""
        if self._link is not None:
            self._link.reconnect(wait_for_backoff=wait_for_backoff)
