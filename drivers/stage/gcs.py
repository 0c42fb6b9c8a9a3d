"""Serial driver of the Z-stage controller: the PI GCS 2.0 subset of ``shared/spec/zstage-gcs.md``.

The public API is in micrometres; the wire carries millimetres with 6 decimals (1 nm resolution). Commands that
have no answer are each followed by ``ERR?`` inside the same locked exchange, so every refusal surfaces as a
:class:`~drivers.errors.ControllerError` naming the command that caused it, and a stop sent from another thread
cannot read (and clear) an error meant for a move.

After a lost link, :meth:`GcsStage.reconnect` connects again (see :mod:`drivers.serial_link`): it re-reads the
travel range and sets the velocity this driver set before, since a power-cycled controller forgets it. It does not
reference the axis (that moves it): a restarted controller reports ``referenced`` false until it is homed.
"""

from __future__ import annotations

import math
import time

from drivers.errors import ControllerError, DeviceTimeout, NotConnected, ProtocolError
from drivers.serial_link import SerialLink
from drivers.stage.base import Stage
from drivers.stage.checks import (check_soft_limits, check_target, check_timeout, check_velocity,
                                  require_finite)
from drivers.stage.model import MEANING, STOPPED

DEVICE = "stage"
_MOTION_STATUS, _READY_STATUS, _STOP_ALL = b"\x05", b"\x07", b"\x18"
_READY, _BUSY = "\xb1", "\xb0"
_MAX_LINES = 64


class GcsStage(Stage):
    """One axis of a PI GCS controller, over any pyserial URL.

    Parameters
    ----------
    port
        ``/dev/ttyUSB0``, a pty path, ``socket://host:50000``, ...
    baudrate
        Line speed.
    timeout_s
        Longest wait for one answer; every request either completes or raises within it.
    min_um, max_um
        Soft travel limits. Each one not given is read from the controller (``TMN?`` / ``TMX?``) at :meth:`open`.
        Given limits replace the controller's; a target beyond the controller's own range is then refused by the
        controller (error 7).
    poll_s
        Interval of the ``ONT?`` / ``#7`` polling while waiting.
    """

    def __init__(self, port: str, *, baudrate: int = 115200, timeout_s: float = 1.0, min_um: float | None = None,
                 max_um: float | None = None, poll_s: float = 0.005) -> None:
        self._config_limits = check_soft_limits(min_um, max_um)
        if not poll_s > 0:
            raise ValueError(f"stage: poll_s must be positive, got {poll_s!r}")
        self._link = SerialLink(port, baudrate=baudrate, timeout_s=timeout_s, device=DEVICE,
                                handshake=self._handshake)
        self._limits_um: tuple[float, float] | None = None
        self._velocity_set_um_s: float | None = None
        self._poll_s = poll_s

    # -- connection ------------------------------------------------------------------------------------------
    def open(self) -> None:
        """Connect and read the travel range; raises (and stays closed) if the controller does not answer."""
        self._link.open()

    def _handshake(self) -> None:
        # Read even when both limits are configured: it proves the controller answers.
        controller = (self._read_mm("TMN?") * 1000.0, self._read_mm("TMX?") * 1000.0)
        low, high = (mine if mine is not None else theirs for mine, theirs in zip(self._config_limits, controller))
        if low >= high:
            raise ValueError(f"stage: travel limits {low} .. {high} µm are empty (check min_um / max_um)")
        self._limits_um = (low, high)
        if self._velocity_set_um_s is not None:
            self.command(f"VEL 1 {self._velocity_set_um_s / 1000.0:.6f}")

    def close(self) -> None:
        self._link.close()
        self._limits_um = None
        self._velocity_set_um_s = None

    # -- protocol --------------------------------------------------------------------------------------------
    def query(self, command: str) -> list[str]:
        """Send one GCS command that has an answer; return the answer's lines without their framing."""
        with self._link.lock:
            self._link.send(command.encode("ascii") + b"\n", command=command)
            return self._read_answer(command)

    def _read_answer(self, command: str, *, encoding: str = "ascii") -> list[str]:
        deadline = self._link.deadline()
        lines: list[str] = []
        while len(lines) < _MAX_LINES:
            raw = self._link.read_line(deadline, command=command)
            try:
                text = raw.decode(encoding)
            except UnicodeDecodeError:
                raise ProtocolError(f"answer is not {encoding.upper()}: {raw!r}", device=DEVICE,
                                    command=command) from None
            if text.endswith(" \n"):
                lines.append(text[:-2])
            else:
                lines.append(text[:-1])
                return lines
        raise ProtocolError(f"answer has more than {_MAX_LINES} lines", device=DEVICE, command=command)

    def command(self, command: str) -> None:
        """Send one GCS command that has no answer, then ``ERR?``; raise :class:`ControllerError` if it failed."""
        code = self._checked(command.encode("ascii") + b"\n", command)
        self._raise_for(code, command)

    def _checked(self, payload: bytes, command: str) -> int:
        """Send ``payload`` and ``ERR?`` in one write; return the error code. Errors name ``command``.

        One write, not two: over TCP a second small segment would wait for the first one's delayed ACK (~40 ms).
        """
        with self._link.lock:
            self._link.send(payload + b"ERR?\n", command=command)
            lines = self._read_answer(command)
        if len(lines) != 1 or not lines[0].isdigit():
            raise ProtocolError(f"ERR? answered {lines!r}, expected an error code", device=DEVICE, command=command)
        return int(lines[0])

    @staticmethod
    def _raise_for(code: int, command: str) -> None:
        if code:
            raise ControllerError(MEANING.get(code, "controller error"), code=code, device=DEVICE, command=command)

    def _read_axis(self, name: str) -> str:
        command = f"{name} 1"
        lines = self.query(command)
        if len(lines) != 1 or not lines[0].startswith("1="):
            raise ProtocolError(f"expected '1=<value>', got {lines!r}", device=DEVICE, command=command)
        return lines[0][2:]

    def _read_mm(self, name: str) -> float:
        value = self._read_axis(name)
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not math.isfinite(number):
            raise ProtocolError(f"expected a number, got {value!r}", device=DEVICE, command=f"{name} 1")
        return number

    def _read_flag(self, name: str) -> bool:
        value = self._read_axis(name)
        if value not in ("0", "1"):
            raise ProtocolError(f"expected 0 or 1, got {value!r}", device=DEVICE, command=f"{name} 1")
        return value == "1"

    def _single_byte(self, byte: bytes, name: str) -> str:
        with self._link.lock:
            self._link.send(byte, command=name)
            # latin-1: the ready byte (0xB1) is not ASCII.
            lines = self._read_answer(name, encoding="latin-1")
        if len(lines) != 1:
            raise ProtocolError(f"expected one line, got {lines!r}", device=DEVICE, command=name)
        return lines[0]

    # -- Stage API -------------------------------------------------------------------------------------------
    def identify(self) -> str:
        lines = self.query("*IDN?")
        if len(lines) != 1 or not lines[0].isprintable():
            raise ProtocolError(f"unexpected identification {lines!r}", device=DEVICE, command="*IDN?")
        return lines[0]

    def servo_on(self) -> bool:
        return self._read_flag("SVO?")

    def is_referenced(self) -> bool:
        return self._read_flag("FRF?")

    def controller_ready(self) -> bool:
        """``#7``: false while the controller is busy (a reference move is running)."""
        answer = self._single_byte(_READY_STATUS, "#7")
        if answer not in (_READY, _BUSY):
            raise ProtocolError(f"expected 0xB1 or 0xB0, got {answer!r}", device=DEVICE, command="#7")
        return answer == _READY

    def home(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + check_timeout(timeout_s)
        self.command("SVO 1 1")
        self.command("FRF 1")
        while not self.controller_ready():
            if time.monotonic() >= deadline:
                raise DeviceTimeout(f"reference move not finished within {timeout_s:g} s", device=DEVICE,
                                    command="FRF 1")
            time.sleep(self._poll_s)
        if not self.is_referenced():
            raise ControllerError("the reference move ended before the axis was referenced (stopped?)",
                                  device=DEVICE, command="FRF 1")
        self.wait_on_target(max(0.0, deadline - time.monotonic()))

    def travel_um(self) -> tuple[float, float]:
        if self._limits_um is None:
            raise NotConnected("not open: the travel range is read at open()", device=DEVICE, command="TMN? 1")
        return self._limits_um

    def move_to(self, z_um: float) -> None:
        z_um = require_finite(z_um, "z_um")
        check_target(z_um, self.travel_um(), f"z_um = {z_um:g}")
        self.command(f"MOV 1 {z_um / 1000.0:.6f}")

    def move_by(self, dz_um: float) -> None:
        dz_um = require_finite(dz_um, "dz_um")
        target_um = self.target_um() + dz_um
        check_target(target_um, self.travel_um(), f"dz_um = {dz_um:g} (to {target_um:g} µm)")
        self.command(f"MVR 1 {dz_um / 1000.0:.6f}")

    def wait_on_target(self, timeout_s: float) -> None:
        # The lock is taken per ONT? exchange, not for the whole wait, so a stop from another thread goes through.
        deadline = time.monotonic() + check_timeout(timeout_s)
        while not self.on_target():
            if time.monotonic() >= deadline:
                raise DeviceTimeout(f"axis not on target within {timeout_s:g} s", device=DEVICE, command="ONT? 1")
            time.sleep(self._poll_s)

    def position_um(self) -> float:
        return self._read_mm("POS?") * 1000.0

    def target_um(self) -> float:
        return self._read_mm("MOV?") * 1000.0

    def on_target(self) -> bool:
        return self._read_flag("ONT?")

    def is_moving(self) -> bool:
        answer = self._single_byte(_MOTION_STATUS, "#5")
        try:
            return bool(int(answer, 16) & 1)
        except ValueError:
            raise ProtocolError(f"expected a hex bitmask, got {answer!r}", device=DEVICE, command="#5") from None

    def stop(self) -> None:
        """``#24`` (stop all), then ``ERR?``: error 10 is the controller confirming the stop and is swallowed."""
        code = self._checked(_STOP_ALL, "#24")
        if code != STOPPED:
            self._raise_for(code, "#24")

    def velocity_um_s(self) -> float:
        return self._read_mm("VEL?") * 1000.0

    def set_velocity_um_s(self, velocity_um_s: float) -> None:
        velocity_um_s = check_velocity(velocity_um_s)
        self.command(f"VEL 1 {velocity_um_s / 1000.0:.6f}")
        self._velocity_set_um_s = velocity_um_s

