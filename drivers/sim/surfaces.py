"""Test surfaces with exact height maps, in physical units.

Every generator returns a :class:`Surface` sampled on the sensor grid: ``height_um[i, j]`` is the exact height of
the surface at the object point ``(x, y) = (j * px_um, i * px_um)``, and ``albedo`` is its reflectance in [0, 1].
Heights are relative to the base plane (0 µm) of the part; the stage coordinate in which a height is in focus is
the same number (see :mod:`drivers.sim.optics`).

Texture is what makes focus measurable. Each generator takes the same texture options:

``texture``
    ``"procedural"`` (seeded multi-scale band-limited noise, like a machined or etched surface), ``"image"``
    (a natural image: scikit-image's bundled ``camera`` picture, or ``texture_image`` if given), ``"none"``
    (uniform albedo: nothing to focus on anywhere), or an (h, w) array used as the albedo pattern.
``textureless``
    Optional (H, W) bool mask of regions made uniform (mean albedo), so tests can check that a method reports them
    invalid rather than inventing a height. :attr:`Surface.textured` records where texture remains.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from drivers.sim._validate import check_positive
from drivers.sim.filters import gaussian_blur

TEXTURES = ("procedural", "image", "none")


@dataclass(frozen=True)
class Surface:
    """A surface on the sensor grid.

    Attributes
    ----------
    height_um
        (H, W) float64, exact heights in micrometres.
    albedo
        (H, W) float32 reflectance in [0, 1].
    px_um
        Lateral sampling (object-side pixel size), µm per pixel.
    textured
        (H, W) bool, True where the albedo carries texture (False in textureless regions).
    name
        Which generator made it, for reports.
    """

    height_um: np.ndarray
    albedo: np.ndarray
    px_um: float
    textured: np.ndarray
    name: str = "surface"

    @property
    def shape(self) -> tuple[int, int]:
        return self.height_um.shape  # type: ignore[return-value]


def _check_shape(shape: tuple[int, int]) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be (height, width), got {shape!r}") from None
    if h < 2 or w < 2:
        raise ValueError(f"shape must be at least (2, 2) pixels, got {shape!r}")
    return h, w


def _grid_um(shape: tuple[int, int], px_um: float) -> tuple[np.ndarray, np.ndarray]:
    """x as a (1, W) row and y as an (H, 1) column: broadcasting builds full maps only where needed."""
    h, w = shape
    return np.arange(w, dtype=np.float64)[None, :] * px_um, np.arange(h, dtype=np.float64)[:, None] * px_um


def procedural_texture(shape: tuple[int, int], px_um: float, *, scale_um: float = 3.0, seed: int = 0) -> np.ndarray:
    """Seeded band-limited noise in [0, 1] with features from ``scale_um`` up to ~8x that.

    Octaves of Gaussian-filtered white noise with 1/f amplitude weights; the finest octave is never below 1.5 px so
    the pattern is not aliased by the sensor grid.
    """
    h, w = _check_shape(shape)
    check_positive("texture_scale_um", scale_um)
    rng = np.random.default_rng(seed)
    sigma0_px = max(scale_um / px_um, 1.5) / 2.0
    out = np.zeros((h, w), np.float32)
    for octave in range(4):
        sigma = sigma0_px * 2.0**octave
        noise = rng.standard_normal((h, w), dtype=np.float32)
        layer = gaussian_blur(noise, sigma)
        layer /= layer.std() + 1e-12
        out += layer / 2.0**octave * (1.0 if octave == 0 else 0.7)
    out -= out.mean()
    out /= 3.0 * out.std() + 1e-12
    return np.clip(out + 0.5, 0.0, 1.0)


def _image_texture(shape: tuple[int, int], image: np.ndarray | str | Path | None) -> np.ndarray:
    if image is None:
        from skimage import data  # the bundled test images ship inside the wheel

        image = data.camera()
    elif isinstance(image, (str, Path)):
        loaded = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH)
        if loaded is None:
            raise ValueError(f"texture_image: cannot read an image from {str(image)!r}")
        image = loaded
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 3:
        img = img.mean(axis=2)
    if img.ndim != 2 or min(img.shape) < 2:
        raise ValueError(f"texture_image must be a 2-D image, got shape {img.shape}")
    h, w = shape
    # Tile rather than stretch, so the image's own scale is kept on any sensor size.
    reps = (int(np.ceil(h / img.shape[0])), int(np.ceil(w / img.shape[1])))
    img = np.tile(img, reps)[:h, :w]
    lo, hi = float(img.min()), float(img.max())
    return (img - lo) / (hi - lo) if hi > lo else np.full((h, w), 0.5, np.float32)


def make_albedo(
    shape: tuple[int, int],
    px_um: float,
    *,
    texture: str | np.ndarray = "procedural",
    texture_seed: int = 0,
    texture_scale_um: float = 3.0,
    texture_image: np.ndarray | str | Path | None = None,
    mean_albedo: float = 0.5,
    contrast: float = 0.8,
    textureless: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Albedo map and textured mask for the texture options described in the module docstring.

    Returns
    -------
    albedo : (H, W) float32 in [0, 1]
    textured : (H, W) bool
    """
    h, w = _check_shape(shape)
    if not 0.0 <= mean_albedo <= 1.0:
        raise ValueError(f"mean_albedo must be in [0, 1], got {mean_albedo!r}")
    if not 0.0 <= contrast <= 1.0:
        raise ValueError(f"contrast must be in [0, 1], got {contrast!r}")
    if isinstance(texture, np.ndarray):
        pattern = _image_texture((h, w), texture)
    elif texture == "procedural":
        pattern = procedural_texture((h, w), px_um, scale_um=texture_scale_um, seed=texture_seed)
    elif texture == "image":
        pattern = _image_texture((h, w), texture_image)
    elif texture == "none":
        pattern = np.full((h, w), 0.5, np.float32)
    else:
        raise ValueError(f"texture must be one of {TEXTURES} or an image array, got {texture!r}")
    # Map the [0, 1] pattern around the mean so the albedo never leaves [0, 1].
    amplitude = contrast * min(mean_albedo, 1.0 - mean_albedo)
    albedo = (mean_albedo + 2.0 * amplitude * (pattern - 0.5)).astype(np.float32)
    textured = np.full((h, w), texture != "none" if isinstance(texture, str) else True)
    if textureless is not None:
        mask = np.asarray(textureless, dtype=bool)
        if mask.shape != (h, w):
            raise ValueError(f"textureless mask must have shape {(h, w)}, got {mask.shape}")
        albedo[mask] = mean_albedo
        textured &= ~mask
    return np.clip(albedo, 0.0, 1.0), textured


def _surface(height: np.ndarray, shape: tuple[int, int], px_um: float, name: str,
             texture_options: dict) -> Surface:
    albedo, textured = make_albedo(shape, px_um, **texture_options)
    height = np.ascontiguousarray(np.broadcast_to(height, shape), dtype=np.float64)
    return Surface(height_um=height, albedo=albedo, px_um=px_um, textured=textured, name=name)


def step(
    shape: tuple[int, int],
    px_um: float,
    *,
    height_um: float = 50.0,
    edge_x_um: float | None = None,
    base_um: float = 0.0,
    **texture_options,
) -> Surface:
    """A straight step: ``base_um`` left of ``edge_x_um`` (default: image centre), ``base_um + height_um`` right."""
    shape = _check_shape(shape)
    px_um = check_positive("px_um", px_um)
    x, _ = _grid_um(shape, px_um)
    edge = (shape[1] - 1) * px_um / 2.0 if edge_x_um is None else float(edge_x_um)
    height = np.where(x >= edge, base_um + float(height_um), base_um)
    return _surface(height, shape, px_um, "step", texture_options)


def spherical_cap(
    shape: tuple[int, int],
    px_um: float,
    *,
    radius_um: float,
    height_um: float,
    center_um: tuple[float, float] | None = None,
    **texture_options,
) -> Surface:
    """A spherical cap of sphere radius ``radius_um`` rising ``height_um`` above a flat base at 0 µm.

    The cap's base radius is ``sqrt(h (2R - h))``; ``center_um`` is its (x, y) centre (default: image centre).
    """
    shape = _check_shape(shape)
    px_um = check_positive("px_um", px_um)
    r_sphere = check_positive("radius_um", radius_um)
    cap = check_positive("height_um", height_um)
    if cap > r_sphere:
        raise ValueError(f"height_um ({cap}) must not exceed radius_um ({r_sphere}) for a spherical cap")
    x, y = _grid_um(shape, px_um)
    cx, cy = ((shape[1] - 1) * px_um / 2.0, (shape[0] - 1) * px_um / 2.0) if center_um is None else center_um
    r2 = (x - cx) ** 2 + (y - cy) ** 2
    height = np.sqrt(np.maximum(r_sphere**2 - r2, 0.0)) - (r_sphere - cap)
    return _surface(np.maximum(height, 0.0), shape, px_um, "spherical_cap", texture_options)


def truncated_pyramids(
    shape: tuple[int, int],
    px_um: float,
    *,
    height_um: float = 50.0,
    pitch_um: float = 150.0,
    base_frac: float = 0.8,
    top_frac: float = 0.35,
    **texture_options,
) -> Surface:
    """A square array of truncated pyramids (square frusta) on a flat base at 0 µm.

    Each cell of ``pitch_um`` holds one frustum: base side ``base_frac * pitch_um``, top side
    ``top_frac * pitch_um``, flat top at ``height_um``.
    """
    shape = _check_shape(shape)
    px_um = check_positive("px_um", px_um)
    pitch = check_positive("pitch_um", pitch_um)
    top = check_positive("height_um", height_um)
    if not 0.0 < top_frac < base_frac <= 1.0:
        raise ValueError(f"need 0 < top_frac < base_frac <= 1, got top_frac={top_frac}, base_frac={base_frac}")
    x, y = _grid_um(shape, px_um)
    # Chebyshev distance from the nearest cell centre gives square level sets.
    dx = np.abs((x % pitch) - pitch / 2.0)
    dy = np.abs((y % pitch) - pitch / 2.0)
    d = np.maximum(dx, dy)
    half_base, half_top = base_frac * pitch / 2.0, top_frac * pitch / 2.0
    height = top * np.clip((half_base - d) / (half_base - half_top), 0.0, 1.0)
    return _surface(height, shape, px_um, "truncated_pyramids", texture_options)


def v_grooves(
    shape: tuple[int, int],
    px_um: float,
    *,
    depth_um: float = 30.0,
    pitch_um: float = 100.0,
    land_frac: float = 0.2,
    **texture_options,
) -> Surface:
    """Parallel V-grooves running along y, cut into a top surface at ``depth_um`` down to 0 µm.

    Each period of ``pitch_um`` is a flat land (``land_frac`` of the pitch) and a symmetric V.
    """
    shape = _check_shape(shape)
    px_um = check_positive("px_um", px_um)
    pitch = check_positive("pitch_um", pitch_um)
    depth = check_positive("depth_um", depth_um)
    if not 0.0 <= land_frac < 1.0:
        raise ValueError(f"land_frac must be in [0, 1), got {land_frac!r}")
    x, _ = _grid_um(shape, px_um)
    half_v = (1.0 - land_frac) * pitch / 2.0
    d = np.abs((x % pitch) - pitch / 2.0)  # distance from the groove bottom
    height = depth * np.clip(d / half_v, 0.0, 1.0)
    return _surface(height, shape, px_um, "v_grooves", texture_options)


def tilted_plane(
    shape: tuple[int, int],
    px_um: float,
    *,
    slope_x: float = 0.05,
    slope_y: float = 0.0,
    offset_um: float = 0.0,
    **texture_options,
) -> Surface:
    """A plane ``offset_um + slope_x * x + slope_y * y`` (slopes in µm per µm, x and y from the top-left pixel)."""
    shape = _check_shape(shape)
    px_um = check_positive("px_um", px_um)
    x, y = _grid_um(shape, px_um)
    height = float(offset_um) + float(slope_x) * x + float(slope_y) * y
    return _surface(height, shape, px_um, "tilted_plane", texture_options)


def ball_and_wire(
    shape: tuple[int, int],
    px_um: float,
    *,
    ball_diameter_um: float = 60.0,
    ball_height_um: float = 20.0,
    wire_diameter_um: float = 20.0,
    loop_height_um: float = 120.0,
    pad_height_um: float = 5.0,
    **texture_options,
) -> Surface:
    """A wire bond: a pad, a flattened ball bond on it and a wire loop arching to the stitch on the other side.

    The substrate is at 0 µm, the pad (central 80 % of the field) at ``pad_height_um``. The ball is a half
    ellipsoid of diameter ``ball_diameter_um`` and height ``ball_height_um`` at 20 % of the width; the wire (a round
    tube of ``wire_diameter_um``) leaves the ball top, rises along a parabola to ``loop_height_um`` above the pad
    and comes down to the stitch at 85 % of the width. The height map is the top of whatever is highest.
    """
    shape = _check_shape(shape)
    px_um = check_positive("px_um", px_um)
    for name, value in (("ball_diameter_um", ball_diameter_um), ("ball_height_um", ball_height_um),
                        ("wire_diameter_um", wire_diameter_um), ("loop_height_um", loop_height_um)):
        check_positive(name, value)
    if pad_height_um < 0:
        raise ValueError(f"pad_height_um must be >= 0, got {pad_height_um!r}")
    h, w = shape
    x, y = _grid_um(shape, px_um)
    width_um, height_img_um = (w - 1) * px_um, (h - 1) * px_um
    cy = height_img_um / 2.0
    pad = (np.abs(x - width_um / 2) <= 0.4 * width_um) & (np.abs(y - cy) <= 0.4 * height_img_um)
    height = np.where(pad, float(pad_height_um), 0.0)

    bx = 0.2 * width_um
    rb = ball_diameter_um / 2.0
    ball = 1.0 - ((x - bx) ** 2 + (y - cy) ** 2) / rb**2
    height = np.maximum(height, np.where(ball > 0, pad_height_um + ball_height_um * np.sqrt(np.clip(ball, 0, 1)),
                                         -np.inf))

    # The wire's centre line z_c(x) is a parabola from the ball top (x0) to the stitch (x1), peaking at loop height.
    x0, x1 = bx, 0.85 * width_um
    rw = wire_diameter_um / 2.0
    z0 = pad_height_um + ball_height_um
    z1 = 0.0 + rw  # the stitch lies on the substrate
    peak = pad_height_um + loop_height_um
    t = np.clip((x - x0) / (x1 - x0), 0.0, 1.0)
    # Quadratic Bezier through z0 -> control -> z1 reaching `peak` at its maximum (t where derivative is zero).
    control = 2.0 * peak - (z0 + z1) / 2.0
    zc = (1 - t) ** 2 * z0 + 2 * t * (1 - t) * control + t**2 * z1
    across = 1.0 - ((y - cy) / rw) ** 2
    on_wire = (x >= x0) & (x <= x1) & (across > 0)
    wire_top = zc + rw * np.sqrt(np.clip(across, 0.0, 1.0))
    height = np.where(on_wire, np.maximum(height, wire_top), height)
    return _surface(height, shape, px_um, "ball_and_wire", texture_options)


def from_file(path: str | Path, px_um: float, **texture_options) -> Surface:
    """A height map read from a ``.npy`` or ``.tif``/``.tiff`` file (2-D, heights in µm)."""
    px_um = check_positive("px_um", px_um)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        height = np.load(path, allow_pickle=False)
    elif suffix in (".tif", ".tiff"):
        import tifffile

        height = tifffile.imread(path)
    else:
        raise ValueError(f"surface file {str(path)!r}: expected .npy, .tif or .tiff")
    height = np.asarray(height, dtype=np.float64)
    if height.ndim != 2:
        raise ValueError(f"surface file {str(path)!r}: expected a 2-D height map, got shape {height.shape}")
    _check_shape(height.shape)
    if not np.all(np.isfinite(height)):
        raise ValueError(f"surface file {str(path)!r}: height map contains NaN or infinite values")
    return _surface(height, height.shape, px_um, f"file:{path.name}", texture_options)
