"""Argument checks shared by the stage backends, so that both refuse bad input with the same ``ValueError``."""

from __future__ import annotations

import math
import numbers


def is_finite_number(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def require_finite(value: object, name: str) -> float:
    if not is_finite_number(value):
        raise ValueError(f"stage: {name} must be a finite number, got {value!r}")
    return float(value)


def check_timeout(timeout_s: object) -> float:
    if not (is_finite_number(timeout_s) and timeout_s >= 0):
        raise ValueError(f"stage: timeout_s must be a non-negative number, got {timeout_s!r}")
    return float(timeout_s)


def check_velocity(velocity_um_s: object) -> float:
    if not (is_finite_number(velocity_um_s) and velocity_um_s > 0):
        raise ValueError(f"stage: velocity_um_s must be a positive number, got {velocity_um_s!r}")
    return float(velocity_um_s)


def check_soft_limits(min_um: float | None, max_um: float | None) -> tuple[float | None, float | None]:
    """Configured soft limits; ``None`` means "the controller's"."""
    for name, value in (("min_um", min_um), ("max_um", max_um)):
        if value is not None:
            require_finite(value, name)
    if min_um is not None and max_um is not None and min_um >= max_um:
        raise ValueError(f"stage: min_um ({min_um}) must be below max_um ({max_um})")
    return min_um, max_um


def check_target(target_um: float, limits_um: tuple[float, float], what: str) -> None:
    low, high = limits_um
    if not low <= target_um <= high:
        raise ValueError(f"stage: {what} outside the travel range {low:g} .. {high:g} µm")
