"""The world a simulated camera looks at: one surface under one head, shaking, at a given stage height.

:class:`SimWorld` renders a digitised frame for (stage z, illumination, exposure, gain, pixel format, ROI, time)
and keeps the ground truth a test or a benchmark compares against: the height map, and the true vibration offset
of every frame it rendered. It is thread-safe (the simulated camera renders from its acquisition thread while a
test reads the truth).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from drivers.camera.base import BIT_DEPTH, Roi
from drivers.sim import surfaces
from drivers.sim.optics import MicroscopeOptics
from drivers.sim.sensor import SensorModel
from drivers.sim.surfaces import Surface
from drivers.sim.vibration import Vibration


@dataclass(frozen=True)
class WorldFrame:
    """One digitised frame and the truth behind it.

    ``offset_px`` is the true vibration displacement (dx, dy) of the object, in object pixels (``px_um``): for the
    microscope the frame content is moved by exactly that many sensor pixels.
    """

    image: np.ndarray
    z_um: float
    t_s: float
    offset_px: tuple[float, float]
    illumination: float
    exposure_us: float
    gain_db: float
    pixel_format: str
    roi: Roi


class SimWorld:
    """A surface under the optics, with sensor and vibration models.

    Parameters
    ----------
    surface
        What lies under the lens, sampled at ``optics.px_um`` on a grid of the sensor's size.
    optics
        :class:`~drivers.sim.optics.MicroscopeOptics` or :class:`~drivers.sim.mla.MlaOptics`; anything with a
        ``renderer(surface)`` whose ``render_view(z_um, offset_px)`` gives the noise-free irradiance.
    full_well_e, read_noise_e, flux_e_per_us
        Sensor model (see :class:`~drivers.sim.sensor.SensorModel`); bit depth, exposure and gain come per frame.
    vibration
        Frame jitter, sampled at each frame's mid-exposure time; ``None`` for a still machine.
    seed
        Seeds the sensor noise.
    history
        How many recent frames' truth (time, z, offset) to keep in :attr:`frames_truth`.
    """

    def __init__(
        self,
        surface: Surface,
        optics: object,
        *,
        full_well_e: float = 10000.0,
        read_noise_e: float = 3.0,
        flux_e_per_us: float = 4.0,
        vibration: Vibration | None = None,
        seed: int = 0,
        history: int = 10000,
    ) -> None:
        self.surface = surface
        self.optics = optics
        self.renderer = optics.renderer(surface)  # type: ignore[attr-defined]
        # Validates the sensor parameters once, at construction, with the field names in the error.
        self._sensor = SensorModel(full_well_e=full_well_e, read_noise_e=read_noise_e, flux_e_per_us=flux_e_per_us)
        self.vibration = vibration or Vibration(0.0)
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._truth: deque[tuple[float, float, float, float]] = deque(maxlen=history)

    def place(self, surface: Surface) -> None:
        """Put another part (or a white calibration target) under the lens."""
        renderer = self.optics.renderer(surface)  # type: ignore[attr-defined]
        with self._lock:
            self.surface, self.renderer = surface, renderer

    # -- geometry and ground truth ---------------------------------------------------------------------------
    @property
    def sensor_height(self) -> int:
        return self.surface.shape[0]

    @property
    def sensor_width(self) -> int:
        return self.surface.shape[1]

    @property
    def px_um(self) -> float:
        return self.surface.px_um

    @property
    def height_um(self) -> np.ndarray:
        """(H, W) true surface height at each object pixel, unshifted (a copy)."""
        return self.surface.height_um.copy()

    @property
    def frames_truth(self) -> np.ndarray:
        """(N, 4) rows (t_s, z_um, dx_px, dy_px) of the most recent rendered frames, oldest first."""
        with self._lock:
            return np.array(self._truth, dtype=np.float64).reshape(-1, 4)

    def offset_px(self, t_s: float) -> tuple[float, float]:
        dx, dy = self.vibration.offsets_px(float(t_s))
        return float(dx), float(dy)

    def sensor_model(self, exposure_us: float, gain_db: float, pixel_format: str) -> SensorModel:
        if pixel_format not in BIT_DEPTH:
            raise ValueError(f"pixel_format must be one of {tuple(BIT_DEPTH)}, got {pixel_format!r}")
        s = self._sensor
        return SensorModel(full_well_e=s.full_well_e, read_noise_e=s.read_noise_e, flux_e_per_us=s.flux_e_per_us,
                           bit_depth=BIT_DEPTH[pixel_format], exposure_us=exposure_us, gain_db=gain_db)

    # -- rendering -------------------------------------------------------------------------------------------
    def irradiance(self, z_um: float, offset_px: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """Noise-free full-sensor irradiance (float32, 1.0 = white on axis) at stage height ``z_um``."""
        z = float(z_um)
        if not np.isfinite(z):
            raise ValueError(f"z_um must be finite, got {z_um!r}")
        with self._lock:
            return self.renderer.render_view(z, offset_px)

    def render(
        self,
        *,
        z_um: float,
        illumination: float = 1.0,
        exposure_us: float = 2000.0,
        gain_db: float = 0.0,
        pixel_format: str = "Mono8",
        roi: Roi | None = None,
        t_s: float = 0.0,
    ) -> WorldFrame:
        """A digitised frame as the sensor would read it out.

        Parameters
        ----------
        z_um
            Stage height (in focus where it equals the surface height).
        illumination
            Light on the part relative to nominal (0 = dark: the frame holds read noise only).
        exposure_us, gain_db, pixel_format
            Sensor settings; the pixel format sets the bit depth (Mono8 -> uint8, deeper -> uint16).
        roi
            Region of the sensor to read (default: all of it).
        t_s
            Mid-exposure time on the world's clock, where the vibration is sampled.
        """
        sensor = self.sensor_model(exposure_us, gain_db, pixel_format)
        roi = roi or Roi(0, 0, self.sensor_width, self.sensor_height)
        self.check_roi(roi)
        offset = self.offset_px(t_s)
        full = self.irradiance(z_um, offset)
        window = full[roi.offset_y:roi.offset_y + roi.height, roi.offset_x:roi.offset_x + roi.width]
        with self._lock:
            image = sensor.expose(window, self._rng, illumination)
            self._truth.append((float(t_s), float(z_um), *offset))
        return WorldFrame(image=image, z_um=float(z_um), t_s=float(t_s), offset_px=offset,
                          illumination=float(illumination), exposure_us=float(exposure_us), gain_db=float(gain_db),
                          pixel_format=pixel_format, roi=roi)

    def check_roi(self, roi: Roi) -> None:
        if roi.width < 1 or roi.height < 1 or roi.offset_x < 0 or roi.offset_y < 0:
            raise ValueError(f"roi must have positive size and non-negative offsets, got {roi}")
        if roi.offset_x + roi.width > self.sensor_width or roi.offset_y + roi.height > self.sensor_height:
            raise ValueError(f"roi {roi} exceeds the {self.sensor_width}x{self.sensor_height} sensor")


def surface_from_config(kind: str, shape: tuple[int, int], px_um: float, height_um: float,
                        surface_file: str | None = None, seed: int = 0, texture_scale_um: float = 3.0) -> Surface:
    """The built-in surface ``kind`` scaled to the field of view and to ``height_um``, procedurally textured."""
    h, w = shape
    field_um = min(h, w) * px_um
    texture = {"texture_seed": seed, "texture_scale_um": texture_scale_um}
    if kind == "step":
        return surfaces.step(shape, px_um, height_um=height_um, **texture)
    if kind == "spherical_cap":
        base_radius = max(0.4 * field_um, height_um)  # a cap cannot be higher than its sphere's radius
        radius = (base_radius**2 + height_um**2) / (2.0 * height_um)
        return surfaces.spherical_cap(shape, px_um, radius_um=radius, height_um=height_um, **texture)
    if kind == "pyramids":
        return surfaces.truncated_pyramids(shape, px_um, height_um=height_um, pitch_um=field_um / 3.0, **texture)
    if kind == "v_grooves":
        return surfaces.v_grooves(shape, px_um, depth_um=height_um, pitch_um=w * px_um / 4.0, **texture)
    if kind == "ball_and_wire":
        scale = field_um / 400.0
        return surfaces.ball_and_wire(shape, px_um, loop_height_um=height_um, ball_diameter_um=60.0 * scale,
                                      ball_height_um=min(20.0 * scale, height_um / 3.0),
                                      wire_diameter_um=20.0 * scale, **texture)
    if kind == "tilted_plane":
        return surfaces.tilted_plane(shape, px_um, slope_x=height_um / (w * px_um), **texture)
    if kind == "file":
        if not surface_file:
            raise ValueError("simulator.surface_file: the 'file' surface needs the path of a height map")
        loaded = surfaces.from_file(surface_file, px_um, **texture)
        if loaded.shape[0] < h or loaded.shape[1] < w:
            raise ValueError(f"simulator.surface_file: the height map is {loaded.shape[1]}x{loaded.shape[0]} px, "
                             f"smaller than the {w}x{h} sensor")
        y0, x0 = (loaded.shape[0] - h) // 2, (loaded.shape[1] - w) // 2
        return surfaces.Surface(height_um=loaded.height_um[y0:y0 + h, x0:x0 + w].copy(),
                                albedo=loaded.albedo[y0:y0 + h, x0:x0 + w].copy(), px_um=px_um,
                                textured=loaded.textured[y0:y0 + h, x0:x0 + w].copy(), name=loaded.name)
    raise ValueError(f"simulator.surface: unknown surface {kind!r}")


def world_from_config(optics, simulator) -> SimWorld:
    """Build the simulated world from the configuration's ``[optics]`` and ``[simulator]`` sections.

    Parameters
    ----------
    optics : drivers.config.OpticsConfig
        ``kind = "microscope"`` renders focus variation; ``"autostereoscopic"`` puts the micro-lens array
        (``optics.mla``, seed 001 Table 1 defaults when absent) in front of the sensor.
    simulator : drivers.config.SimulatorConfig
        Surface, sensor size and noise, vibration, seed.
    """
    shape = (simulator.sensor_height, simulator.sensor_width)
    if optics.kind == "autostereoscopic":
        from drivers.sim.mla import MlaOptics

        from drivers.config import MlaConfig

        mla = optics.mla or MlaConfig()
        head = MlaOptics(
            na=optics.na, magnification=optics.magnification, sensor_pixel_um=optics.sensor_pixel_um,
            wavelength_um=optics.wavelength_um, pitch_um=mla.pitch_um, focal_length_um=mla.focal_length_um,
            image_distance_um=mla.image_distance_um, packing=mla.packing, rotation_deg=mla.rotation_deg,
        )
        # Texture finer than a lenslet resolves would leave the EIs blank: twice the lenslet-view blur.
        texture_scale_um = 2.0 * head.lenslet_view_optics().diffraction_sigma_um
    else:
        head = MicroscopeOptics(na=optics.na, magnification=optics.magnification,
                                sensor_pixel_um=optics.sensor_pixel_um, wavelength_um=optics.wavelength_um)
        texture_scale_um = 3.0
    surface = surface_from_config(simulator.surface, shape, head.px_um, simulator.height_um,
                                  simulator.surface_file, simulator.seed, texture_scale_um)
    vibration = Vibration(simulator.vibration_rms_px, seed=simulator.seed + 1)
    return SimWorld(surface, head, full_well_e=simulator.full_well_e, read_noise_e=simulator.read_noise_e,
                    vibration=vibration, seed=simulator.seed)
