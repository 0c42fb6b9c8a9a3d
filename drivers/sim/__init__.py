"""The physical instrument simulator: surfaces with exact heights, microscope and micro-lens-array optics,
sensor noise, machine vibration, and the world a simulated camera looks at.

Units: heights and lateral sizes in micrometres, times in seconds, offsets in pixels.
"""

from drivers.sim import surfaces
from drivers.sim.optics import DefocusRenderer, MicroscopeOptics
from drivers.sim.sensor import SensorModel
from drivers.sim.stack import FocusStack, render_focus_stack
from drivers.sim.surfaces import Surface
from drivers.sim.vibration import Vibration, VibrationSpectrum
from drivers.sim.world import SimWorld, WorldFrame, world_from_config

__all__ = [
    "DefocusRenderer",
    "FocusStack",
    "MicroscopeOptics",
    "SensorModel",
    "SimWorld",
    "Surface",
    "Vibration",
    "VibrationSpectrum",
    "WorldFrame",
    "render_focus_stack",
    "surfaces",
    "world_from_config",
]
