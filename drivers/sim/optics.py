"""Conventional (focus-variation) microscope optics: depth-variant defocus with a diffraction floor.

Convention: the stage coordinate ``z_um`` is the height of the focal plane in the surface's height coordinates,
so a surface point of height ``h`` is in focus when ``z_um == h`` and its defocus is ``dz = z_um - h``.

Blur model (object space). A point at defocus ``dz`` is spread over the geometric blur disc of radius
``R = |dz| tan(asin(NA))``, whose second moment per axis is ``R^2 / 4``; diffraction adds the Airy core,
approximated by a Gaussian of ``sigma_d = 0.21 lambda / NA`` (Zhang, Zerubia & Olivo-Marin 2007, the paraxial
widefield fit). The point-spread function is taken Gaussian with ``sigma^2 = sigma_d^2 + R^2 / 4``. The resulting
depth of field ``lambda / NA^2 + e / (M NA)`` is ~9.5 µm at the defaults (NA 0.28, 0.55 µm, 3.45 µm pixels, 5x).

Rendering (the layered "scatter" model). Each pixel's blur width falls between two precomputed levels of a
geometric ladder ``sigma_l = sigma_d * r^l``; the pixel's radiance is split between the two levels by linear
interpolation in sigma, each level's layer is blurred once (through an image pyramid for wide blurs) and the
layers are summed. Light from an out-of-focus neighbour therefore spills over an in-focus edge, as it does in a
real microscope (seed 002, section 2), and a flat surface renders exactly as one Gaussian blur. What is not
modelled: occlusion (a high point does not hide what lies behind its blur cone), aberrations, slope-dependent
reflectance, the non-Gaussian ring structure of defocus PSFs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.sim._validate import check_na, check_positive
from drivers.sim.filters import gaussian_blur, shift_image
from drivers.sim.surfaces import Surface

# Three levels per octave of blur: a linear mix of Gaussians whose widths differ by 2^(1/3) is within a few per
# cent of the Gaussian in between, well below what focus measures resolve.
LEVEL_RATIO = 2.0 ** (1.0 / 3.0)
# Servo jitter of a settled stage is tens of nanometres, far below the depth of field: views whose stage heights
# differ by less than this share one rendering.
Z_REUSE_UM = 0.05


@dataclass(frozen=True)
class Objective:
    """Objective and sensor, shared by both heads.

    Parameters
    ----------
    na
        Object-side numerical aperture (seed 001, Table 1: 0.28).
    magnification
        Lateral magnification onto the sensor.
    sensor_pixel_um
        Sensor pixel pitch (3.45 µm, seed 001 Table 1). Object-side pixel: ``px_um = sensor_pixel_um /
        magnification`` (0.69 µm at the defaults): the grid a surface is sampled on.
    wavelength_um
        Illumination centre wavelength.
    vignetting
        Relative irradiance lost at the sensor corners (0 = none), falling off as the squared radius.
    """

    na: float = 0.28
    magnification: float = 5.0
    sensor_pixel_um: float = 3.45
    wavelength_um: float = 0.55
    vignetting: float = 0.0

    def __post_init__(self) -> None:
        check_na(self.na)
        for name in ("magnification", "sensor_pixel_um", "wavelength_um"):
            check_positive(name, getattr(self, name))
        if not 0.0 <= self.vignetting < 1.0:
            raise ValueError(f"vignetting must be in [0, 1), got {self.vignetting!r}")

    @property
    def px_um(self) -> float:
        return self.sensor_pixel_um / self.magnification


@dataclass(frozen=True)
class MicroscopeOptics(Objective):
    """Imaging optics of the focus-variation head: the :class:`Objective` alone (its parameters)."""

    @property
    def diffraction_sigma_um(self) -> float:
        return 0.21 * self.wavelength_um / self.na

    @property
    def depth_of_field_um(self) -> float:
        """Classical total depth of field ``lambda / NA^2 + e / (M NA)``."""
        return self.wavelength_um / self.na**2 + self.sensor_pixel_um / (self.magnification * self.na)

    def blur_sigma_um(self, defocus_um: np.ndarray | float) -> np.ndarray:
        """Gaussian PSF width (object space, µm) at the given defocus (µm)."""
        tan_theta = self.na / np.sqrt(1.0 - self.na**2)
        geometric = np.abs(np.asarray(defocus_um, dtype=np.float64)) * tan_theta / 2.0
        return np.sqrt(self.diffraction_sigma_um**2 + geometric**2)

    def renderer(self, surface: Surface) -> "DefocusRenderer":
        return DefocusRenderer(surface, self)


class DefocusRenderer:
    """Noise-free image (relative irradiance, albedo units) of one surface through one set of optics.

    Build once per surface; :meth:`render` then costs one blur per blur level that the slice needs.

    Parameters
    ----------
    surface
        The surface; its ``px_um`` must equal ``optics.px_um`` (the surface is sampled on the sensor grid).
    optics
        The microscope.
    """

    def __init__(self, surface: Surface, optics: MicroscopeOptics) -> None:
        check_sampling(surface, optics)
        self.surface = surface
        self.optics = optics
        self._albedo = np.ascontiguousarray(surface.albedo, dtype=np.float32)
        self._height = surface.height_um.astype(np.float32)
        self._sigma0_px = optics.diffraction_sigma_um / optics.px_um
        self._gain = vignetting_map(surface.shape, optics.vignetting)
        self._cached_z: float | None = None
        self._cached: np.ndarray | None = None

    def render_view(self, z_um: float, offset_px: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """:meth:`render` with the object displaced by ``offset_px`` (dx, dy); reuses the last rendering when the
        stage has not moved by :data:`Z_REUSE_UM`. Not thread-safe (the caller serialises)."""
        z = float(z_um)
        if self._cached_z is None or abs(z - self._cached_z) >= Z_REUSE_UM:
            self._cached, self._cached_z = self.render(z), z
        return shift_image(self._cached, *offset_px)

    def render(self, z_um: float) -> np.ndarray:
        """(H, W) float32 irradiance at stage height ``z_um``, 1.0 for a white pixel on axis."""
        optics = self.optics
        tan_theta = optics.na / np.sqrt(1.0 - optics.na**2)
        # sigma_px^2 = sigma_d^2 + (|dz| tan(theta) / 2)^2, all in float32 and in place: this runs per frame.
        sigma = self._height - np.float32(z_um)
        np.multiply(sigma, sigma, out=sigma)
        sigma *= np.float32((tan_theta / 2.0 / optics.px_um) ** 2)
        sigma += np.float32(self._sigma0_px**2)
        np.sqrt(sigma, out=sigma)
        u = np.log(sigma * np.float32(1.0 / self._sigma0_px))
        u *= np.float32(1.0 / np.log(LEVEL_RATIO))
        np.maximum(u, 0.0, out=u)  # rounding can dip a hair below the diffraction floor
        lower = u.astype(np.int16)  # floor, u >= 0
        n_levels = int(lower.max()) + 2
        ladder = (self._sigma0_px * LEVEL_RATIO ** np.arange(n_levels)).astype(np.float32)
        # Linear interpolation in sigma between the two enclosing levels of the ladder.
        frac = sigma / ladder[lower]
        frac -= np.float32(1.0)
        frac *= np.float32(1.0 / (LEVEL_RATIO - 1.0))
        upper_part = (self._albedo * frac).ravel()
        lower_part = self._albedo.ravel() - upper_part
        # Pixels grouped by level (a radix sort of small integers), so building each layer touches only its pixels.
        order = np.argsort(lower.ravel(), kind="stable")
        bounds = np.searchsorted(lower.ravel()[order], np.arange(n_levels + 1))
        out = np.zeros_like(self._albedo)
        layer = np.zeros(self._albedo.size, np.float32)
        for level in range(int(lower.min()), n_levels):
            here = order[bounds[level]:bounds[level + 1]]
            below = order[bounds[level - 1]:bounds[level]] if level > 0 else order[:0]
            if here.size == 0 and below.size == 0:
                continue
            layer[here] = lower_part[here]
            layer[below] = upper_part[below]
            out += gaussian_blur(layer.reshape(self._albedo.shape), float(ladder[level]))
            layer[here] = 0.0
            layer[below] = 0.0
        if self._gain is not None:
            out *= self._gain
        return out


def check_sampling(surface: Surface, optics: Objective) -> None:
    """Renderers map surface pixels to sensor pixels one to one: refuse a surface sampled otherwise."""
    if not np.isclose(surface.px_um, optics.px_um, rtol=1e-6):
        raise ValueError(
            f"surface.px_um ({surface.px_um}) differs from optics.px_um ({optics.px_um} = sensor_pixel_um / "
            "magnification); build the surface at the optics' sampling"
        )


def vignetting_map(shape: tuple[int, int], vignetting: float) -> np.ndarray | None:
    """Relative irradiance ``1 - vignetting * (r / r_corner)^2`` of an objective's field; None when no loss."""
    if vignetting == 0.0:
        return None
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((x - (w - 1) / 2) ** 2 + (y - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    return (1.0 - vignetting * r2).astype(np.float32)
