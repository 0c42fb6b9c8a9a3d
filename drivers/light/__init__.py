"""LED illumination controller: the protocol every backend implements, and the backends."""

from drivers.light.base import ChannelState, Light

__all__ = ["ChannelState", "Light"]
