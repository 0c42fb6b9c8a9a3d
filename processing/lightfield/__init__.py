"""Light-field (micro-lens array) processing: grid calibration, elemental images, refocusing, depth."""

from processing.lightfield.grid import PACKINGS, LensletGrid, calibrate_grid

__all__ = ["PACKINGS", "LensletGrid", "calibrate_grid"]
