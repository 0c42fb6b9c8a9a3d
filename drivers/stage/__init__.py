"""Motorized Z-stage: the protocol every backend implements, and the backends."""

from drivers.stage.base import Stage, StageStatus

__all__ = ["Stage", "StageStatus"]
