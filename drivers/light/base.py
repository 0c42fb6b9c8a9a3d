"""The illumination protocol: named LED channels, each on/off with an intensity in percent."""

from __future__ import annotations

import abc
from dataclasses import dataclass

from drivers.serial_link import Reconnectable


@dataclass(frozen=True)
class ChannelState:
    on: bool
    intensity_pct: float


class Light(Reconnectable, abc.ABC):
    """An LED controller with a few channels (``"A"``, ``"B"``, ``"C"``).

    Implementations: :class:`drivers.light.pe.PeLight` (serial, pE-300 style) and
    :class:`drivers.light.simulated.SimulatedLight` (in-process).
    """

    @abc.abstractmethod
    def open(self) -> None: ...

    @abc.abstractmethod
    def close(self) -> None:
        """Disconnect. Does not change the light. Idempotent."""

    def __enter__(self) -> "Light":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @abc.abstractmethod
    def identify(self) -> str: ...

    @abc.abstractmethod
    def channels(self) -> tuple[str, ...]: ...

    @abc.abstractmethod
    def set_intensity(self, channel: str, intensity_pct: float) -> None:
        """Set a channel's intensity, 0..100 %. ``ValueError`` outside that range or for an unknown channel."""

    @abc.abstractmethod
    def set_on(self, channel: str, on: bool) -> None: ...

    @abc.abstractmethod
    def state(self) -> dict[str, ChannelState]: ...

    def apply(self, intensities_pct: dict[str, float]) -> None:
        """Light exactly the given channels at the given intensities; all others off."""
        unknown = set(intensities_pct) - set(self.channels())
        if unknown:
            raise ValueError(f"light: unknown channel(s) {sorted(unknown)}; this controller has {list(self.channels())}")
        for channel in self.channels():
            if intensities_pct.get(channel, 0) > 0:
                self.set_intensity(channel, intensities_pct[channel])
                self.set_on(channel, True)
            else:
                self.set_on(channel, False)

    def off(self) -> None:
        """All channels off. Safe in any state."""
        for channel in self.channels():
            self.set_on(channel, False)
