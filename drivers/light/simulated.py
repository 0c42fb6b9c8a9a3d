"""In-process simulated LED controller: the :class:`~drivers.light.model.LightModel` behind the :class:`Light` API.

Same model as the serial emulator, so it switches, selects and rises like the controller behind
:class:`~drivers.light.pe.PeLight`. :meth:`SimulatedLight.illumination` is what the simulated camera reads.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

from drivers.errors import NotConnected
from drivers.light.base import ChannelState, Light
from drivers.light.checks import check_channel, check_intensity
from drivers.light.model import CHANNELS, LightModel, LightParams

DEVICE = "light"


class SimulatedLight(Light):
    """A simulated three-channel LED controller.

    Parameters
    ----------
    params
        Channel wavelengths, per-channel scale, rise time.
    clock
        Monotonic time in seconds (tests pass a fake clock to step the LED rise exactly).
    """

    def __init__(self, *, params: LightParams | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.model = LightModel(params, clock=clock)
        self._open = False
        self._lock = threading.Lock()

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    def _model(self, command: str) -> LightModel:
        if not self._open:
            raise NotConnected("simulated light is not open", device=DEVICE, command=command)
        return self.model

    def identify(self) -> str:
        self._model("identify")
        return "pE-300-SIM, firmware simulated"

    def channels(self) -> tuple[str, ...]:
        return CHANNELS

    def set_intensity(self, channel: str, intensity_pct: float) -> None:
        check_channel(channel, CHANNELS)
        self._model("set_intensity").set_intensity(channel, check_intensity(intensity_pct))

    def set_on(self, channel: str, on: bool) -> None:
        self._switch([check_channel(channel, CHANNELS)], on)

    def off(self) -> None:
        self._switch(list(CHANNELS), False)

    def _switch(self, wanted: list[str], on: bool) -> None:
        # As the controller does it: select exactly the wanted channels, then switch the selection.
        model = self._model("set_on")
        with self._lock:
            for name in CHANNELS:
                model.select(name, name in wanted)
            model.switch_selected(on)

    def state(self) -> dict[str, ChannelState]:
        return {name: ChannelState(on=st.on, intensity_pct=float(st.intensity_pct))
                for name, st in self._model("state").status().items()}

    def illumination(self) -> float:
        """Light the camera sees now: sum over lit channels of scale x intensity/100, with the LEDs' rise."""
        return self.model.illumination()
