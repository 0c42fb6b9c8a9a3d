"""Focus stacks: a Z-sweep of a surface through the microscope, with vibration and sensor noise."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.sim.filters import shift_image
from drivers.sim.optics import DefocusRenderer, MicroscopeOptics
from drivers.sim.sensor import SensorModel
from drivers.sim.surfaces import Surface
from drivers.sim.vibration import Vibration, VibrationSpectrum


@dataclass(frozen=True)
class FocusStack:
    """A rendered Z-sweep and its ground truth.

    Attributes
    ----------
    stack
        (K, H, W) frames, uint8 for 8-bit sensors, uint16 otherwise.
    z_um
        (K,) stage height of each frame.
    height_um
        (H, W) true surface height at each sensor pixel of the unshifted (reference) view.
    px_um
        Object-side pixel size.
    offsets_px
        (K, 2) true frame jitter (dx, dy): frame k shows the reference view moved by +dx, +dy pixels,
        ``frame_k(x, y) = frame_ref(x - dx, y - dy)``.
    textured
        (H, W) bool, where the surface has texture (elsewhere no focus method can know the height).
    bit_depth
        Sensor bit depth of ``stack``.
    """

    stack: np.ndarray
    z_um: np.ndarray
    height_um: np.ndarray
    px_um: float
    offsets_px: np.ndarray
    textured: np.ndarray
    bit_depth: int


def render_focus_stack(
    surface: Surface,
    z_um: np.ndarray,
    *,
    optics: MicroscopeOptics | None = None,
    sensor: SensorModel | None = None,
    vibration_rms_px: float = 0.0,
    vibration_spectrum: VibrationSpectrum | None = None,
    frame_interval_s: float = 0.05,
    illumination: float = 1.0,
    seed: int = 0,
) -> FocusStack:
    """Render the frames a Z-sweep of ``surface`` would record.

    Parameters
    ----------
    surface
        The object, sampled at ``optics.px_um``.
    z_um
        Stage heights of the frames (µm; in focus where equal to the surface height).
    optics, sensor
        Microscope and sensor; defaults as in :class:`MicroscopeOptics` and :class:`SensorModel`.
    vibration_rms_px
        Radial RMS of the frame jitter (seed 000, Fig. 8); 0 for a still machine.
    vibration_spectrum
        Shape of the jitter spectrum (default: a 45 Hz resonance).
    frame_interval_s
        Time between frames, at which the vibration process is sampled.
    illumination
        Illumination factor (1.0 = nominal).
    seed
        Seeds the noise and the vibration trajectory.

    Returns
    -------
    FocusStack
        Frames, stage heights and ground truth.
    """
    optics = optics or MicroscopeOptics()
    sensor = sensor or SensorModel()
    z = np.asarray(z_um, dtype=np.float64)
    if z.ndim != 1 or z.size == 0:
        raise ValueError(f"z_um must be a non-empty 1-D sequence of stage heights, got shape {z.shape}")
    if not np.all(np.isfinite(z)):
        raise ValueError("z_um contains NaN or infinite values")
    if not (np.isfinite(frame_interval_s) and frame_interval_s > 0):
        raise ValueError(f"frame_interval_s must be positive, got {frame_interval_s!r}")
    renderer = DefocusRenderer(surface, optics)
    rng = np.random.default_rng(seed)
    vibration = Vibration(vibration_rms_px, vibration_spectrum, seed=seed + 1)
    offsets = vibration.offsets_px(np.arange(z.size) * frame_interval_s)
    frames = np.empty((z.size, *surface.shape), dtype=sensor.dtype)
    for k, zk in enumerate(z):
        irradiance = shift_image(renderer.render(zk), *offsets[k])
        frames[k] = sensor.expose(irradiance, rng, illumination)
    return FocusStack(stack=frames, z_um=z, height_um=surface.height_um.copy(), px_um=surface.px_um,
                      offsets_px=offsets, textured=surface.textured.copy(), bit_depth=sensor.bit_depth)
