"""Emulator of the LED controller (``shared/spec/led-pe.md``, pE-300 command set) over a :class:`LightModel`.

Serve it with :class:`drivers.emulation.EmulatorServer` (pty or TCP), or ``omm3d emulate light --pty``.
"""

from __future__ import annotations

import re
import threading

from drivers.emulation import LineEmulator
from drivers.light.model import CHANNELS, LightFault, LightModel

MODEL = "pE-300-EMU"
VERSION = "1.0.0"
_INTENSITY = re.compile(r"C([A-Z])I(\d{1,3})")
_CHANNEL_COMMAND = re.compile(r"C([A-Z])([SX?])")


def css_line(model: LightModel) -> str:
    """The global status: per channel its letter, S/X (selected), N/F (on), three-digit intensity."""
    return "CSS" + "".join(
        f"{name}{'S' if st.selected else 'X'}{'N' if st.on else 'F'}{st.intensity_pct:03d}"
        for name, st in model.status().items()
    )


class PeEmulator(LineEmulator):
    """pE-style controller: CR-terminated commands, one answer line each (CR LF). Thread-safe.

    Parameters
    ----------
    model
        The LEDs; a default :class:`LightModel` if not given.
    """

    eol = b"\r"
    ignored = b"\n"

    def __init__(self, model: LightModel | None = None) -> None:
        self.model = model or LightModel()
        self._lock = threading.Lock()

    def command(self, line: str) -> bytes:
        with self._lock:
            try:
                answer = self._answer(line)
            except LightFault as fault:
                answer = f"ERR:{fault}"
        return answer.encode("ascii") + b"\r\n"

    def _answer(self, line: str) -> str:
        model = self.model
        if line == "XMODEL":
            return f"XMODEL:{MODEL}"
        if line == "XVER":
            return f"XVER:{VERSION}"
        if line == "LAMS":
            return "LAMS:" + ",".join(f"{ch}={nm}" for ch, nm in zip(CHANNELS, model.params.wavelengths_nm))
        if line == "CSS?":
            return css_line(model)
        if line in ("CSN", "CSF"):
            model.switch_selected(line == "CSN")
            return css_line(model)
        if line in ("PORT:P=ON", "PORT:P=OFF"):
            model.pod_enabled = line == "PORT:P=ON"
            return line
        match = _INTENSITY.fullmatch(line)
        if match:
            model.set_intensity(match[1], int(match[2]))
            return css_line(model)
        match = _CHANNEL_COMMAND.fullmatch(line)
        if match:
            channel, action = match[1], match[2]
            if action == "?":
                st = model.status().get(channel)
                if st is None:
                    raise LightFault(f"unknown channel {channel!r}")
                return f"C{channel}{st.intensity_pct:03d}{'N' if st.on else 'F'}"
            model.select(channel, action == "S")
            return css_line(model)
        raise LightFault(f"unknown command {line!r}")
