"""Argument checks shared by the light backends, so that both refuse bad input with the same ``ValueError``."""

from __future__ import annotations

import math
import numbers


def check_channel(channel: object, channels: tuple[str, ...]) -> str:
    if channel not in channels:
        raise ValueError(f"light: unknown channel {channel!r}; this controller has {list(channels)}")
    return channel


def check_intensity(intensity_pct: object) -> int:
    """The intensity to send: 0..100 %, rounded to the controller's 1 % steps."""
    if not (isinstance(intensity_pct, numbers.Real) and not isinstance(intensity_pct, bool)
            and math.isfinite(intensity_pct) and 0 <= intensity_pct <= 100):
        raise ValueError(f"light: intensity_pct must be a number in 0..100, got {intensity_pct!r}")
    return int(round(intensity_pct))
