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

__all__ = [
    "DefocusRenderer",
    "FocusStack",
    "MicroscopeOptics",
    "SensorModel",
    "Surface",
    "Vibration",
    "VibrationSpectrum",
    "render_focus_stack",
    "surfaces",
]
