"""Autostereoscopic optics: a micro-lens array (MLA) in front of the sensor, rendered by ray casting.

Geometry (integral imaging in the focused, Keplerian configuration; seed 001 section 2 and Fig. 1). The objective
(magnification ``M``) forms an intermediate image of the part; the stage's focal plane is imaged at a distance
``a = image_distance_um`` in front of the MLA. Each lenslet (focal length ``f``, pitch ``p``) re-images that plane
onto the sensor at the gap ``g = 1 / (1/f - 1/a)`` behind it, so each lenslet records a small inverted perspective
view: an elemental image (EI). A surface point at height ``h`` above the focal plane (``dz = h - z_stage``) has
its intermediate image at ``A = a - M^2 dz`` from the MLA, and the same point appears in neighbouring EIs displaced
(in EI-local coordinates, along the lenslet step) by the disparity

    d = g p / A                                               (sensor µm; divide by the pixel pitch for px)

which is what depth-from-refocusing inverts (:meth:`MlaOptics.disparity_px`).

Rendering. Each sensor pixel ``s`` belongs to its nearest lenslet ``c`` (rectangular or hexagonal packing, small
rotation and offset). Its chief ray through the lenslet centre meets the focal plane at object position
``X0 = (c + a (c - s) / g) / M`` and climbs with lateral slope ``t = M (c - s) / g`` per µm of height; the ray is
cast onto the height map by fixed-point iteration of ``h = H(X0 - t (h - z))`` (converges where ``|t grad H| < 1``,
i.e. everywhere but on vertical walls, whose few pixels keep the last iterate). What the pixel sees is the
surface albedo there, blurred by what the lenslet's narrow cone leaves unresolved: diffraction and defocus of an
object-side aperture ``NA_l = M p / (2 a)``, rendered with the microscope model (:mod:`drivers.sim.optics`) at
that NA. The EI is lit inside the image of the objective's pupil, a disc of ``fill_factor * p`` with a soft edge
and a mild cos^4-like fall-off; that profile alone is the white (flat-field) image used for calibration. The
objective is taken image-side telecentric, so the white-image spot centres are the lenslet centres.

Not modelled: occlusion between lenslet views (the first hit along a ray is not searched beyond the fixed point),
lenslet aberrations, crosstalk between EIs, the objective's field curvature.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from drivers.sim._validate import check_positive
from drivers.sim.optics import Z_REUSE_UM, DefocusRenderer, MicroscopeOptics, Objective, check_sampling, vignetting_map
from drivers.sim.surfaces import Surface

PACKINGS = ("rectangular", "hexagonal")
# Fixed-point iterations of the ray cast; each shrinks the error by |t grad H| (~0.1 on 60° flanks at the defaults).
_RAY_ITERATIONS = 3
_EDGE_PX = 1.5  # soft edge of an EI's pupil image


@dataclass(frozen=True)
class MlaOptics(Objective):
    """Objective plus micro-lens array. Defaults: seed 001, Table 1 (3.45 µm pixels, 150 µm pitch, f = 5.6 mm).

    Parameters
    ----------
    na, magnification, sensor_pixel_um, wavelength_um, vignetting
        The :class:`~drivers.sim.optics.Objective` and sensor; the objective's vignetting shapes the white image
        and every frame alike.
    pitch_um
        Lenslet pitch.
    focal_length_um
        Lenslet focal length.
    image_distance_um
        Distance ``a`` from the MLA to the intermediate image of the stage's focal plane; the default ``3 f``
        gives a lenslet magnification of 1/2 and a disparity of about half an EI.
    packing
        ``"rectangular"`` or ``"hexagonal"`` lenslet grid.
    rotation_deg
        Rotation of the lenslet grid on the sensor.
    offset_px
        Displacement (x, y) of the lenslet grid from the sensor centre, in pixels.
    fill_factor
        Diameter of each EI's illuminated disc relative to the pitch.
    """

    pitch_um: float = 150.0
    focal_length_um: float = 5600.0
    image_distance_um: float = 16800.0
    packing: str = "rectangular"
    rotation_deg: float = 0.0
    offset_px: tuple[float, float] = (0.0, 0.0)
    fill_factor: float = 0.95

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("pitch_um", "focal_length_um"):
            check_positive(name, getattr(self, name))
        if not (np.isfinite(self.image_distance_um) and self.image_distance_um > self.focal_length_um):
            raise ValueError(f"image_distance_um must exceed focal_length_um ({self.focal_length_um}) for the "
                             f"lenslets to focus it, got {self.image_distance_um!r}")
        if self.packing not in PACKINGS:
            raise ValueError(f"packing must be one of {PACKINGS}, got {self.packing!r}")
        if not (np.isfinite(self.rotation_deg) and abs(self.rotation_deg) <= 45.0):
            raise ValueError(f"rotation_deg must be within ±45°, got {self.rotation_deg!r}")
        if not 0.0 < self.fill_factor <= 1.0:
            raise ValueError(f"fill_factor must be in (0, 1], got {self.fill_factor!r}")
        if self.pitch_px < 4:
            raise ValueError(f"pitch_um ({self.pitch_um}) must span at least 4 sensor pixels")

    @property
    def pitch_px(self) -> float:
        return self.pitch_um / self.sensor_pixel_um

    @property
    def gap_um(self) -> float:
        """MLA-to-sensor distance that focuses the lenslets on the stage's focal plane."""
        return 1.0 / (1.0 / self.focal_length_um - 1.0 / self.image_distance_um)

    @property
    def lenslet_na(self) -> float:
        """Object-side numerical aperture of one lenslet's view."""
        return self.magnification * self.pitch_um / (2.0 * self.image_distance_um)

    def disparity_px(self, defocus_um: np.ndarray | float) -> np.ndarray:
        """Shift of a point between neighbouring EIs (sensor px) at height ``defocus_um`` above the focal plane."""
        a_point = self.image_distance_um - self.magnification**2 * np.asarray(defocus_um, dtype=np.float64)
        return self.gap_um * self.pitch_um / (a_point * self.sensor_pixel_um)

    def lenslet_view_optics(self, reduction: int = 1) -> MicroscopeOptics:
        """The microscope model of what one lenslet's narrow cone resolves, on the object grid coarsened by
        ``reduction``."""
        return MicroscopeOptics(na=min(self.lenslet_na, self.na), magnification=self.magnification / reduction,
                                sensor_pixel_um=self.sensor_pixel_um, wavelength_um=self.wavelength_um)

    def renderer(self, surface: Surface) -> "MlaRenderer":
        return MlaRenderer(surface, self)


@dataclass(frozen=True)
class LensletGrid:
    """Ground truth of the lenslet array on a sensor.

    Attributes
    ----------
    centres_px
        (N, 2) centres (x, y) in sensor pixels of every lenslet whose centre lies on the sensor, row by row
        (grid rows, then columns).
    indices
        (N, 2) integer grid coordinates (column, row) of those lenslets.
    pitch_px, rotation_deg, packing
        The grid's parameters.
    """

    centres_px: np.ndarray
    indices: np.ndarray
    pitch_px: float
    rotation_deg: float
    packing: str


class MlaRenderer:
    """Elemental-image frames of one surface through one MLA head (see the module docstring).

    The per-pixel lenslet assignment and chief rays are computed once here; each :meth:`render_view` costs one
    lenslet-resolution blur of the albedo (cached per stage height) and a few remaps of the sensor size.
    """

    def __init__(self, surface: Surface, optics: MlaOptics) -> None:
        check_sampling(surface, optics)
        self.surface = surface
        self.optics = optics
        h, w = surface.shape
        self.shape = (h, w)
        self._height = surface.height_um.astype(np.float32)
        # The lenslet view is blurred by several object pixels (diffraction of the small lenslet aperture), so it
        # is rendered on a grid coarsened by a power of two that keeps >= 2.5 px of blur, and sampled from there.
        view = optics.lenslet_view_optics()
        sigma_px = view.diffraction_sigma_um / optics.px_um
        self._reduction = 2 ** max(0, int(np.floor(np.log2(sigma_px / 2.5))))
        self._view = DefocusRenderer(_coarsen(surface, self._reduction), optics.lenslet_view_optics(self._reduction))
        self._cached_z: float | None = None
        self._cached: np.ndarray | None = None

        y, x = np.mgrid[0:h, 0:w].astype(np.float32)
        cx, cy, self.grid = _assign_lenslets(x, y, optics, (h, w))
        # Chief rays on the object grid (object pixel = sensor pixel / M, same origin, so the optical axis cancels):
        # where each ray meets the focal plane, and its lateral slope in object pixels per µm of height.
        ratio = np.float32(optics.image_distance_um / optics.gap_um)
        self._x0 = (cx + ratio * (cx - x)).astype(np.float32)
        self._y0 = (cy + ratio * (cy - y)).astype(np.float32)
        slope = np.float32(optics.magnification**2 / optics.gap_um)
        self._tx = slope * (cx - x)
        self._ty = slope * (cy - y)
        r = np.hypot(x - cx, y - cy)
        radius = optics.fill_factor * optics.pitch_px / 2.0
        edge = np.clip((radius - r) / _EDGE_PX + 0.5, 0.0, 1.0)
        self._pupil = (edge * (1.0 - 0.15 * (r / radius) ** 2)).astype(np.float32)
        objective = vignetting_map((h, w), optics.vignetting)
        if objective is not None:
            self._pupil *= objective
        self.last_hit_um: np.ndarray | None = None

    def white(self) -> np.ndarray:
        """Noise-free white (flat-field) image: a uniform white target, EI by EI (float32, 1.0 at the centres)."""
        return self._pupil.copy()

    def render(self, z_um: float) -> np.ndarray:
        return self.render_view(z_um)

    def render_view(self, z_um: float, offset_px: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """(H, W) float32 EI frame at stage height ``z_um`` with the object displaced by ``offset_px``.

        ``offset_px`` is in object pixels (``px_um``); :attr:`last_hit_um` keeps the height each pixel's ray hit.
        """
        z = float(z_um)
        if self._cached_z is None or abs(z - self._cached_z) >= Z_REUSE_UM:
            self._cached, self._cached_z = self._view.render(z), z
        dx, dy = np.float32(offset_px[0]), np.float32(offset_px[1])
        x0, y0 = self._x0 - dx, self._y0 - dy
        hit = cv2.remap(self._height, x0, y0, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101)
        zf = np.float32(z)
        for _ in range(_RAY_ITERATIONS - 1):
            dz = hit - zf
            hit = cv2.remap(self._height, x0 - self._tx * dz, y0 - self._ty * dz, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REFLECT101)
        dz = hit - zf
        # Fine object pixel X sits at (X - (k - 1) / 2) / k on the k-times coarser grid (area-averaged cells).
        k = np.float32(self._reduction)
        half = (k - np.float32(1.0)) / np.float32(2.0)
        map_x = x0 - self._tx * dz
        map_x -= half
        map_x /= k
        map_y = y0 - self._ty * dz
        map_y -= half
        map_y /= k
        seen = cv2.remap(self._cached, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101)
        self.last_hit_um = hit
        return seen * self._pupil


def _coarsen(surface: Surface, k: int) -> Surface:
    """Area average of a surface over k x k cells (padded by reflection to a multiple of k)."""
    if k == 1:
        return surface
    h, w = surface.shape

    def reduce(a: np.ndarray) -> np.ndarray:
        a = cv2.copyMakeBorder(np.ascontiguousarray(a, dtype=np.float32), 0, (-h) % k, 0, (-w) % k,
                               cv2.BORDER_REFLECT101)
        return cv2.resize(a, (a.shape[1] // k, a.shape[0] // k), interpolation=cv2.INTER_AREA)

    return Surface(height_um=reduce(surface.height_um).astype(np.float64), albedo=reduce(surface.albedo),
                   px_um=surface.px_um * k, textured=reduce(surface.textured) > 0.5, name=surface.name)


def _assign_lenslets(x: np.ndarray, y: np.ndarray, optics: MlaOptics, shape: tuple[int, int]):
    """Centre (cx, cy) of each pixel's nearest lenslet, and the ground-truth grid of the on-sensor lenslets."""
    h, w = shape
    ox = (w - 1) / 2.0 + optics.offset_px[0]
    oy = (h - 1) / 2.0 + optics.offset_px[1]
    theta = np.deg2rad(optics.rotation_deg)
    cos_t, sin_t = np.float32(np.cos(theta)), np.float32(np.sin(theta))
    p = np.float32(optics.pitch_px)
    # Pixel positions in lattice units, in the grid's own (unrotated) frame.
    u = (cos_t * (x - ox) + sin_t * (y - oy)) / p
    v = (-sin_t * (x - ox) + cos_t * (y - oy)) / p
    if optics.packing == "rectangular":
        col, row = np.rint(u), np.rint(v)
        lu, lv = col, row
    else:
        row_h = np.float32(np.sqrt(3.0) / 2.0)
        best = None
        r0 = np.rint(v / row_h)
        for dr in (-1.0, 0.0, 1.0):
            row_c = r0 + dr
            shift = 0.5 * np.mod(row_c, 2.0)
            col_c = np.rint(u - shift)
            du, dv = u - (col_c + shift), v - row_c * row_h
            d2 = du * du + dv * dv
            if best is None:
                best, col, row = d2, col_c, row_c
            else:
                closer = d2 < best
                best = np.where(closer, d2, best)
                col = np.where(closer, col_c, col)
                row = np.where(closer, row_c, row)
        lu, lv = col + 0.5 * np.mod(row, 2.0), row * row_h
    cx = ox + p * (cos_t * lu - sin_t * lv)
    cy = oy + p * (sin_t * lu + cos_t * lv)
    # Ground truth: every lenslet of the lattice whose centre lies on the sensor.
    cols = np.arange(col.min(), col.max() + 1)
    rows = np.arange(row.min(), row.max() + 1)
    gi, gj = (a.ravel() for a in np.meshgrid(cols, rows))
    if optics.packing == "rectangular":
        gu, gv = gi, gj
    else:
        gu, gv = gi + 0.5 * np.mod(gj, 2.0), gj * np.sqrt(3.0) / 2.0
    gx = ox + optics.pitch_px * (np.cos(theta) * gu - np.sin(theta) * gv)
    gy = oy + optics.pitch_px * (np.sin(theta) * gu + np.cos(theta) * gv)
    inside = (gx >= 0) & (gx <= w - 1) & (gy >= 0) & (gy <= h - 1)
    grid = LensletGrid(centres_px=np.stack([gx, gy], axis=1)[inside],
                       indices=np.stack([gi, gj], axis=1)[inside].astype(np.int64), pitch_px=optics.pitch_px,
                       rotation_deg=optics.rotation_deg, packing=optics.packing)
    return cx.astype(np.float32), cy.astype(np.float32), grid
