"""Emulator of the Z-stage controller: the GCS 2.0 subset of ``shared/spec/zstage-gcs.md`` over a :class:`StageModel`.

Serve it with :class:`drivers.emulation.EmulatorServer` (pty or TCP), or ``omm3d emulate stage --pty``.
"""

from __future__ import annotations

import threading

from drivers.emulation import LineEmulator
from drivers.stage.model import PARAMETER_ERROR, STOPPED, UNKNOWN_COMMAND, StageFault, StageModel

AXIS = "1"
IDN = "omm3d,GCS Z-stage emulator,EMU-0001,1.0.0"
READY, BUSY = b"\xb1", b"\xb0"


def frame(lines: list[str]) -> bytes:
    """GCS answer framing: every line but the last ends with a space before LF."""
    return (" \n".join(lines) + "\n").encode("ascii")


class GcsEmulator(LineEmulator):
    """One-axis GCS controller. Thread-safe (several servers may share it).

    Parameters
    ----------
    model
        The axis; a default :class:`StageModel` (spec defaults) if not given.
    """

    eol = b"\n"
    ignored = b"\r"
    immediate = frozenset({0x05, 0x07, 0x18})

    def __init__(self, model: StageModel | None = None) -> None:
        self.model = model or StageModel()
        self._lock = threading.Lock()
        self._error = 0
        # Query name -> reading of the axis, printed as "1=<value>".
        self._queries = {
            "POS?": lambda: f"{self.model.position_mm():.6f}",
            "MOV?": lambda: f"{self.model.target_mm():.6f}",
            "ONT?": lambda: str(int(self.model.on_target())),
            "SVO?": lambda: str(int(self.model.servo())),
            "FRF?": lambda: str(int(self.model.referenced())),
            "VEL?": lambda: f"{self.model.velocity_mm_s():.6f}",
            "TMN?": lambda: f"{self.model.limits_mm()[0]:.6f}",
            "TMX?": lambda: f"{self.model.limits_mm()[1]:.6f}",
        }

    @property
    def error(self) -> int:
        """The error register, as ``ERR?`` would read it (without clearing it)."""
        return self._error

    def _set_error(self, code: int) -> None:
        # Only the last error is kept, as on PI controllers.
        self._error = code

    def command(self, line: str) -> bytes | None:
        with self._lock:
            name, *args = line.split()
            if name == "*IDN?" and not args:
                return frame([IDN])
            if name == "ERR?" and not args:
                code, self._error = self._error, 0
                return frame([str(code)])
            if name in self._queries:
                return self._query(name, args)
            try:
                self._execute(name, args)
            except StageFault as fault:
                self._set_error(fault.code)
            return None

    def _query(self, name: str, args: list[str]) -> bytes | None:
        # Without an axis a query answers for all axes; each named axis gets its own line (multi-line answer).
        axes = args or [AXIS]
        if any(axis != AXIS for axis in axes):
            self._set_error(PARAMETER_ERROR)
            return None
        read = self._queries[name]
        return frame([f"{axis}={read()}" for axis in axes])

    def _execute(self, name: str, args: list[str]) -> None:
        model = self.model
        if (name == "STP" and not args) or (name == "HLT" and args in ([], [AXIS])):
            model.stop()
            self._set_error(STOPPED)
        elif name == "SVO":
            model.set_servo(self._flag(args))
        elif name == "FRF" and args in ([], [AXIS]):
            model.reference()
        elif name == "MOV":
            model.move_to(self._number(args))
        elif name == "MVR":
            model.move_by(self._number(args))
        elif name == "VEL":
            model.set_velocity(self._number(args))
        elif name in ("STP", "HLT", "FRF", "*IDN?", "ERR?"):
            raise StageFault(PARAMETER_ERROR, f"{name}: bad arguments {args}")
        else:
            raise StageFault(UNKNOWN_COMMAND, f"unknown command {name}")

    @staticmethod
    def _axis_value(args: list[str]) -> str:
        if len(args) != 2 or args[0] != AXIS:
            raise StageFault(PARAMETER_ERROR, f"expected '{AXIS} <value>', got {args}")
        return args[1]

    def _number(self, args: list[str]) -> float:
        try:
            return float(self._axis_value(args))
        except ValueError:
            raise StageFault(PARAMETER_ERROR, f"not a number: {args[1]}") from None

    def _flag(self, args: list[str]) -> bool:
        value = self._axis_value(args)
        if value not in ("0", "1"):
            raise StageFault(PARAMETER_ERROR, f"expected 0 or 1, got {value}")
        return value == "1"

    def immediate_command(self, byte: int) -> bytes | None:
        with self._lock:
            if byte == 0x05:
                return f"{int(self.model.moving()):x}\n".encode("ascii")
            if byte == 0x07:
                return (BUSY if self.model.referencing() else READY) + b"\n"
            self.model.stop()
            self._set_error(STOPPED)
            return None
