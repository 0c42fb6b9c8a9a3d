"""Physics of the LED controller: the one model behind the serial emulator and the in-process simulated light.

Each channel is selected or not, on or off, with an integer intensity in percent. Its light output follows the
set level with a first-order rise and fall (time constant :attr:`LightParams.rise_time_s`), computed from the clock
when asked, so no background thread is needed.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

CHANNELS = ("A", "B", "C")


class LightFault(Exception):
    """The controller refuses a request (the emulator answers ``ERR:<reason>``)."""


@dataclass(frozen=True)
class ChannelStatus:
    selected: bool
    on: bool
    intensity_pct: int


@dataclass(frozen=True)
class LightParams:
    """The controller's channels; defaults: three channels, as the pE-300."""

    wavelengths_nm: tuple[int, int, int] = (405, 525, 630)
    # What the camera sees of each channel at 100 %, relative to channel A (sensor response, optics).
    scales: tuple[float, float, float] = (1.0, 1.0, 1.0)
    rise_time_s: float = 0.001

    def __post_init__(self) -> None:
        if len(self.wavelengths_nm) != len(CHANNELS) or len(self.scales) != len(CHANNELS):
            raise ValueError(f"LightParams: wavelengths_nm and scales need one value per channel {CHANNELS}")
        if any(not (math.isfinite(s) and s >= 0) for s in self.scales):
            raise ValueError(f"LightParams.scales must be non-negative numbers, got {self.scales}")
        if not (math.isfinite(self.rise_time_s) and self.rise_time_s >= 0):
            raise ValueError(f"LightParams.rise_time_s must be a non-negative number, got {self.rise_time_s}")


class _Channel:
    __slots__ = ("selected", "on", "intensity", "level_from", "t_change")

    def __init__(self, now: float) -> None:
        self.selected = False
        self.on = False
        self.intensity = 0
        self.level_from = 0.0
        self.t_change = now

    def target(self) -> float:
        return self.intensity / 100.0 if self.on else 0.0


class LightModel:
    """Three LED channels with rise time. Thread-safe.

    Parameters
    ----------
    params
        Channel properties.
    clock
        Monotonic time in seconds; tests pass a fake clock to step time exactly.
    """

    def __init__(self, params: LightParams | None = None, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.params = params or LightParams()
        self._clock = clock
        self._lock = threading.Lock()
        now = clock()
        self._channels = {name: _Channel(now) for name in CHANNELS}
        self.pod_enabled = True

    def _output(self, channel: _Channel, now: float) -> float:
        target = channel.target()
        tau = self.params.rise_time_s
        if tau == 0:
            return target
        return target + (channel.level_from - target) * math.exp(-(now - channel.t_change) / tau)

    def _change(self, channel: _Channel, apply: Callable[[_Channel], None]) -> None:
        # The output continues from where it is now toward the new level.
        now = self._clock()
        channel.level_from = self._output(channel, now)
        channel.t_change = now
        apply(channel)

    def _channel(self, name: str) -> _Channel:
        if name not in self._channels:
            raise LightFault(f"unknown channel {name!r}")
        return self._channels[name]

    # -- commands --------------------------------------------------------------------------------------------
    def select(self, name: str, selected: bool) -> None:
        with self._lock:
            self._channel(name).selected = bool(selected)

    def switch_selected(self, on: bool) -> None:
        """``CSN`` / ``CSF``: only selected channels react."""
        with self._lock:
            for channel in self._channels.values():
                if channel.selected:
                    self._change(channel, lambda c: setattr(c, "on", bool(on)))

    def set_intensity(self, name: str, intensity_pct: int) -> None:
        if not (isinstance(intensity_pct, int) and 0 <= intensity_pct <= 100):
            raise LightFault(f"intensity {intensity_pct!r} outside 0..100")
        with self._lock:
            self._change(self._channel(name), lambda c: setattr(c, "intensity", intensity_pct))

    # -- queries ---------------------------------------------------------------------------------------------
    def status(self) -> dict[str, ChannelStatus]:
        with self._lock:
            return {name: ChannelStatus(c.selected, c.on, c.intensity) for name, c in self._channels.items()}

    def output(self, name: str) -> float:
        """Light output of one channel now, 0..1 of full power (before its scale)."""
        with self._lock:
            return self._output(self._channel(name), self._clock())

    def illumination(self) -> float:
        """What the camera sees now: the sum over channels of scale x output."""
        with self._lock:
            now = self._clock()
            return sum(scale * self._output(c, now) for scale, c in zip(self.params.scales, self._channels.values()))
