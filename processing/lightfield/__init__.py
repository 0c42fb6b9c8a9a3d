"""Light-field (micro-lens array) processing: grid calibration, elemental images, refocusing, depth.

Pipeline: :func:`calibrate_grid` on a white image -> :func:`correct_frame` (dark, flat field) ->
:func:`extract_elemental_images` -> :func:`refocus` (K planes evenly spaced in disparity) ->
:func:`processing.sff.shape_from_focus` (or the views' variance, ``cost='variance'``) -> height via
:class:`MlaGeometry`; :func:`depth_from_light_field` does all after the correction, :func:`fit_height_scale`
calibrates the height scale on a known step or tilted plane.
"""

from processing.lightfield.depth import (
    COSTS,
    LightFieldDepth,
    MlaGeometry,
    depth_from_light_field,
    fit_height_scale,
)
from processing.lightfield.grid import PACKINGS, LensletGrid, calibrate_grid
from processing.lightfield.refocus import (
    ElementalImages,
    RefocusedStack,
    correct_frame,
    extract_elemental_images,
    refocus,
)

__all__ = [
    "COSTS",
    "PACKINGS",
    "ElementalImages",
    "LensletGrid",
    "LightFieldDepth",
    "MlaGeometry",
    "RefocusedStack",
    "calibrate_grid",
    "correct_frame",
    "depth_from_light_field",
    "extract_elemental_images",
    "fit_height_scale",
    "refocus",
]
