"""A device's link and its outages, whatever the link is: one rule for every device that can be lost and found again.

The serial controllers (:class:`drivers.serial_link.SerialLink`) and the GenICam camera
(:class:`drivers.camera.genicam.GenicamCamera`) both keep an :class:`Outage` from the moment their link is found lost
until a reconnection succeeds: since when, how many attempts failed, and when a status read may try again (a bounded
back-off, so a dead device is not hammered). An outage is logged once when it begins and once when it ends, not
once per attempt.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

from drivers.errors import ConnectionLost, DeviceError

log = logging.getLogger("omm3d.devices")

RECONNECT_FIRST_S = 0.25
"""Wait after the first failed reconnection attempt; it doubles with each further failure ..."""
RECONNECT_MAX_S = 5.0
"""... up to this: a device that is back is found within 5 s by a status poll, and a dead one costs one
connection attempt per 5 s."""


@dataclass(frozen=True)
class LinkState:
    """Whether a device's link is up and, while it is lost, since when and when it is tried again.

    Attributes
    ----------
    connected
        True while the link is up (or for a device without a link, such as the simulated ones).
    lost_since
        When the link was lost (``time.time()``); ``None`` while connected.
    attempts
        Failed reconnection attempts since then.
    retry_in_s
        Seconds until a status read tries again (an operator's or a job's attempt does not wait).
    error
        Why it was lost, or why the last attempt failed.
    """

    connected: bool
    lost_since: float | None = None
    attempts: int = 0
    retry_in_s: float = 0.0
    error: str = ""


CONNECTED = LinkState(connected=True)


class Outage:
    """The lost link of one device, from its loss to its reconnection.

    Parameters
    ----------
    device
        Name used in errors and the log (``"stage"``, ``"camera"``).
    """

    def __init__(self, device: str) -> None:
        self.device = device
        self.target = ""  # what the link goes to (a port URL, a camera), named in messages
        self.error = ""
        self._lock = threading.Lock()  # begin() may be called from a status read while a job's call finds the loss
        self._lost_at: float | None = None  # time.monotonic() of the loss; None while connected
        self._lost_wall = 0.0
        self._attempts = 0
        self._next_attempt = 0.0

    @property
    def active(self) -> bool:
        """The link is lost and not reconnected yet."""
        return self._lost_at is not None

    def begin(self, target: str, cause: object, command: str) -> None:
        """The link to ``target`` was found lost by ``command`` because of ``cause``; logged if the outage is new."""
        with self._lock:
            self.error = f"{cause}"
            if self._lost_at is not None:
                return
            self.target = target
            self._lost_at, self._lost_wall = time.monotonic(), time.time()
            self._attempts, self._next_attempt = 0, 0.0
        log.warning("%s: link to %s lost (%s, command %r); reconnecting when it is next used", self.device, target,
                    cause, command)

    def clear(self) -> None:
        """Forget the outage (the device was closed, or opened afresh)."""
        with self._lock:
            self._lost_at = None
            self._attempts = 0

    def state(self) -> LinkState:
        """The outage as a :class:`LinkState` (``connected`` false); only while :attr:`active`."""
        return LinkState(connected=False, lost_since=self._lost_wall, attempts=self._attempts,
                         retry_in_s=max(0.0, self._next_attempt - time.monotonic()), error=self.error)

    def message(self) -> str:
        """``link to TARGET lost N s ago``; only while :attr:`active`."""
        return f"link to {self.target} lost {time.monotonic() - self._lost_at:.1f} s ago"

    def attempt(self, connect: Callable[[], None], *, wait_for_backoff: bool) -> None:
        """One reconnection attempt: ``connect()``, which raises ``DeviceError`` or ``ValueError`` if it fails.

        With ``wait_for_backoff`` (a status read) the attempt is made only once the back-off since the last failed
        one has passed (:data:`RECONNECT_FIRST_S`, doubling up to :data:`RECONNECT_MAX_S`), and ``ConnectionLost``
        says when the next one is due; without it (a job, a command, the operator) it is made now. A failure is
        ``ConnectionLost`` naming the attempt and why it failed; a success ends the outage.
        """
        now = time.monotonic()
        if wait_for_backoff and now < self._next_attempt:
            raise ConnectionLost(f"{self.message()}; next reconnection attempt in {self._next_attempt - now:.1f} s",
                                 device=self.device, command="reconnect")
        try:
            connect()
        except (DeviceError, ValueError) as exc:
            self._attempts += 1
            self.error = str(exc).removeprefix(f"{self.device}: ")
            delay_s = min(RECONNECT_MAX_S, RECONNECT_FIRST_S * 2.0 ** (self._attempts - 1))
            self._next_attempt = time.monotonic() + delay_s
            log.debug("%s: reconnection attempt %d failed: %s", self.device, self._attempts, exc)
            raise ConnectionLost(f"{self.message()}; reconnection attempt {self._attempts} failed: {self.error}",
                                 device=self.device, command="reconnect") from None
        log.warning("%s: reconnected to %s after %.1f s (%d failed attempts)", self.device, self.target,
                    time.monotonic() - self._lost_at, self._attempts)
        self.clear()
