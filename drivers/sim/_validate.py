"""Input checks shared by the simulator's models: one message format, naming the field."""

from __future__ import annotations

import math


def check_positive(name: str, value: float) -> float:
    """``value`` as a float if it is a positive finite number, else ``ValueError`` naming ``name``."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}") from None
    if not (math.isfinite(number) and number > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return number


def check_na(na: float) -> None:
    if not 0.0 < na < 1.0:
        raise ValueError(f"na must be in (0, 1), got {na!r}")
