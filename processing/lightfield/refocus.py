"""Elemental images and digital refocusing by shift-and-sum.

Model (integral imaging; seed 001 Sect. 2.1 and Fig. 1). Lenslet ``n`` at sensor position ``c_n`` records an
elemental image (EI) ``E_n(u)``, ``u`` measured from ``c_n`` in sensor pixels. A surface point whose disparity is
``d`` (the shift of the point between EIs one pitch apart, in pixels) appears in EI ``n`` at
``u_n = a + d q_n`` with ``q_n = (c_n - c_ref) / pitch_px`` the lens position in pitches relative to a reference
lens. Refocusing at the plane of disparity ``d`` therefore sums every EI shifted back by ``d q_n``::

    R_d(y) = sum_n M_n(y + d q_n) E_n(y + d q_n) / sum_n M_n(y + d q_n)

where ``M`` is the EI's valid aperture: the points of disparity ``d`` add up in register at their position
``y = a`` and the others are spread out. Written on the object (``P = c_ref - y pitch / d``, sensor pixels at the
intermediate image, the same grid for every plane), ``R_d(P) = sum_n M E_n(u_n) / sum_n M`` with
``u_n = (d / pitch) (c_n - P)``: each EI is resampled once, directly at those positions (see :func:`refocus`), and
the sum is normalised by the overlap.

References
----------
.. [1] S.-H. Hong, J.-S. Jang, B. Javidi, "Three-dimensional volumetric object reconstruction using computational
       integral imaging", Opt. Express 12 (2004) 483-491 (back-projection of EIs, overlap normalisation).
.. [2] S. Gao, C. F. Cheung, "Autostereoscopic 3D measurement based on adaptive focus volume aggregation", Sensors
       23 (2023) 9419, Sect. 2.1 (trimming, digital refocusing into a stack of depth planes).
.. [3] S. Gao et al., "Multi-frame resolution-enhanced autostereoscopic system for on-machine 3D surface
       metrology", seed 000, Sect. III-D (digital refocusing of EIs, shape from focus).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from processing.lightfield.grid import LensletGrid, check_frame


@dataclass(frozen=True)
class ElementalImages:
    """EIs resampled on a common grid centred on each lens centre (see :func:`extract_elemental_images`).

    Attributes
    ----------
    images
        (N, S, S) float32; pixel ``[k, l]`` is at ``u = (l - S // 2, k - S // 2)`` from the lens centre.
    aperture
        (S, S) float32 in [0, 1]: the valid part of every EI (1 inside the trimmed disc or square).
    centers_px
        (N, 2) lens centres (x, y) on the sensor.
    q
        (N, 2) lens positions in pitches relative to ``reference_px``: the direction and size of each EI's shift.
    reference_px
        (2,) the reference lens centre (the lit lens nearest the mean of the lit centres).
    pitch_px, radius_px
        Lattice pitch and the aperture radius (half-side for a square aperture) in pixels.
    """

    images: np.ndarray
    aperture: np.ndarray
    centers_px: np.ndarray
    q: np.ndarray
    reference_px: np.ndarray
    pitch_px: float
    radius_px: float


def correct_frame(raw: np.ndarray, *, dark: np.ndarray | None = None, white: np.ndarray | None = None,
                  min_white: float = 0.1) -> np.ndarray:
    """Dark- and flat-field-corrected frame: ``(raw - dark) / (white - dark)`` scaled to the white's lit level.

    Parameters
    ----------
    raw : (H, W) ndarray
        The light-field frame.
    dark : (H, W) ndarray, optional
        Dark frame (no light, same exposure), subtracted from ``raw`` and ``white``.
    white : (H, W) ndarray, optional
        White (flat-field) frame. Dividing by it removes each EI's pupil fall-off and the vignetting; where it is
        below ``min_white`` of its 99th percentile (between the EIs) the result is 0.
    min_white : float in (0, 1)
        See ``white``.

    Returns
    -------
    (H, W) ndarray of float32
        Without ``white``: ``raw - dark`` in the raw's units. With it: 1.0 where the scene is as bright as the
        white target.

    References
    ----------
    Seed 001 ([2]_), Sect. 2.1: "calibration, trimming, preliminary denoising".
    """
    check_frame(raw, "raw")
    out = raw.astype(np.float32)
    d = None if dark is None else check_frame(dark, "dark", raw.shape).astype(np.float32)
    if d is not None:
        out -= d
    if white is None:
        return out
    if not 0.0 < float(min_white) < 1.0:
        raise ValueError(f"min_white must be in (0, 1), got {min_white!r}")
    wf = check_frame(white, "white", raw.shape).astype(np.float32)
    if d is not None:
        wf -= d
    level = float(np.percentile(wf, 99))
    if not level > 0:
        raise ValueError("white has no lit pixels (its 99th percentile is not above the dark level)")
    lit = wf > min_white * level
    out = np.divide(out * np.float32(level), wf, out=np.zeros_like(out), where=lit)
    return out / np.float32(level)


def extract_elemental_images(frame: np.ndarray, grid: LensletGrid, *, radius_px: float | None = None,
                             aperture: str = "disk") -> ElementalImages:
    """Cut the EIs out of a frame, each resampled (bilinear) on a grid centred on its lens centre.

    Parameters
    ----------
    frame : (H, W) ndarray
        Light-field frame, best flat-field corrected (:func:`correct_frame`), of ``grid.image_shape``.
    grid : LensletGrid
        From :func:`~processing.lightfield.calibrate_grid`; only lit lenslets are taken.
    radius_px : float, optional
        Trim: radius of the valid disc (half-side of the square). Default ``0.45 * pitch_px``, inside the lit
        pupil image and clear of its soft edge.
    aperture : {'disk', 'square'}
        Shape of the valid part of each EI.

    Returns
    -------
    ElementalImages

    References
    ----------
    Trimming of the EIs, seed 001 ([2]_) Sect. 2.1.
    """
    check_frame(frame, "frame", grid.image_shape)
    if aperture not in ("disk", "square"):
        raise ValueError(f"aperture must be 'disk' or 'square', got {aperture!r}")
    pitch = float(grid.pitch_px)
    radius = 0.45 * pitch if radius_px is None else float(radius_px)
    if not 0.5 <= radius <= 0.75 * pitch:
        raise ValueError(f"radius_px must be in [0.5, {0.75 * pitch:.2f}] (0.75 pitch), got {radius_px!r}")
    lit = grid.lit
    if lit.sum() < 2:
        raise ValueError("grid has fewer than two lit lenslets")
    centers = grid.centers_px[lit]
    half = int(np.ceil(radius))
    size = 2 * half + 1
    # Bilinear resampling at the lens centre's sub-pixel phase: one phase per EI, four taps from one patch.
    base = np.floor(centers).astype(np.int64)
    frac = (centers - base).astype(np.float32)
    pad = half + 2
    padded = np.pad(frame.astype(np.float32), pad)
    windows = np.lib.stride_tricks.sliding_window_view(padded, (size + 1, size + 1))
    p = windows[base[:, 1] + pad - half, base[:, 0] + pad - half]
    fx, fy = frac[:, 0, None, None], frac[:, 1, None, None]
    images = ((1 - fy) * ((1 - fx) * p[:, :-1, :-1] + fx * p[:, :-1, 1:])
              + fy * ((1 - fx) * p[:, 1:, :-1] + fx * p[:, 1:, 1:])).astype(np.float32)
    u = np.arange(size, dtype=np.float32) - half
    if aperture == "disk":
        r = np.hypot(u[None, :], u[:, None])
    else:
        r = np.maximum(np.abs(u[None, :]), np.abs(u[:, None]))
    # Feathered: a raised cosine from the centre to the trim radius. With a few views per point, a hard-edged
    # aperture leaves seams wherever the set of overlapping EIs changes, and out of focus those seams are the
    # sharpest thing in the refocused image; feathered EIs blend without them.
    mask = (0.5 * (1.0 + np.cos(np.pi * np.clip(r / radius, 0.0, 1.0)))).astype(np.float32)
    mean = centers.mean(axis=0)
    ref = centers[np.argmin(np.hypot(*(centers - mean).T))]
    return ElementalImages(images=images, aperture=mask, centers_px=centers, q=(centers - ref) / pitch,
                           reference_px=ref, pitch_px=pitch, radius_px=radius)


@dataclass(frozen=True)
class RefocusedStack:
    """Result of :func:`refocus`.

    Attributes
    ----------
    stack
        (K, H, W) float32 refocused images, plane ``k`` at ``disparity_px[k]``; 0 where no EI reaches. All planes
        share one object-space grid (see ``xi_origin_px``).
    disparity_px
        (K,) disparity of each plane, in pixels per pitch.
    views
        (H, W) float32, the smallest aperture-weighted number of EIs that reached the pixel over all planes.
    full_views
        The smallest ``views`` of a point with all its lenses around it; less means that part of the lenses that
        should see the point are missing (border of the array, dead lenslets).
    xi_origin_px, step_px
        Pixel ``[i, j]`` is the object point ``xi = xi_origin_px - step_px * (j, i)``, where ``xi = c_ref - M X`` in
        sensor pixels (``X`` the lateral object position, ``M`` the objective's magnification). The EIs are
        inverted; the grid runs the other way so that the images stand upright (x grows with the column).
    reference_px
        (2,) sensor position ``c_ref`` of the reference lens.
    pitch_px
        Lattice pitch.
    variance
        (K, H, W) float32 aperture-weighted variance of the views' samples around ``stack`` (``refocus(...,
        variance=True)``; else None): near 0 (the sensor noise) where the plane passes through the surface,
        growing with the views' misregistration off it.
    """

    stack: np.ndarray
    disparity_px: np.ndarray
    views: np.ndarray
    xi_origin_px: np.ndarray
    step_px: float
    reference_px: np.ndarray
    pitch_px: float
    full_views: float
    variance: np.ndarray | None = None

    def lateral_um(self, pixel_um: float, magnification: float) -> tuple[np.ndarray, np.ndarray]:
        """(W,) and (H,) object positions X (columns) and Y (rows) in µm, ``(c_ref - xi) * pixel_um / M``.

        The origin is the object point that the sensor pixel (0, 0) would see through an ideal objective of
        magnification ``magnification`` with ``pixel_um`` sensor pixels (object pixel = sensor pixel / M).
        """
        h, w = self.stack.shape[1:]
        um = float(pixel_um) / float(magnification)
        x = (self.reference_px[0] - self.xi_origin_px[0] + self.step_px * np.arange(w)) * um
        y = (self.reference_px[1] - self.xi_origin_px[1] + self.step_px * np.arange(h)) * um
        return x, y


def _check_disparities(disparities_px: Any) -> np.ndarray:
    d = np.asarray(disparities_px, dtype=np.float64)
    if d.ndim != 1 or d.size < 3:
        raise ValueError(f"disparities_px must be a 1-D sequence of at least 3 values, got shape {d.shape}")
    if not np.isfinite(d).all():
        raise ValueError("disparities_px contains NaN or infinite values")
    steps = np.diff(d)
    if not ((steps > 0).all() or (steps < 0).all()):
        raise ValueError("disparities_px must be strictly monotonic")
    if not ((d > 0).all() or (d < 0).all()):
        raise ValueError("disparities_px must all have one sign (a plane of disparity 0 is at infinity)")
    return d


# Lanczos lobes of the resampling kernel: with 3 (six taps) a sinusoid of up to 0.2 cycles/px keeps its amplitude
# to 1e-4 at every phase; the four-tap cubic convolution (Keys) keeps 0.983 of it at 0.15 cycles/px and half-pixel
# phases, which is more than the whole focus range changes a refocused image (docs/lightfield.md).
_LOBES = 3
# The taps are tabulated at this many sub-pixel phases (nearest): 1/8192 px is far below any other error.
_PHASES = 8192


def _lanczos_table() -> np.ndarray:
    """(_PHASES, 2 _LOBES) float32: taps at ``k0 + t`` (``k0 = floor(x) - _LOBES + 1``) for ``x - floor(x)`` =
    phase / _PHASES, normalised to sum 1."""
    f = (np.arange(_PHASES) + 0.5) / _PHASES
    x = f[:, None] + (_LOBES - 1) - np.arange(2 * _LOBES)[None, :]
    w = np.sinc(x) * np.sinc(x / _LOBES)
    return (w / w.sum(axis=1, keepdims=True)).astype(np.float32)


_TABLE = _lanczos_table()


def _plane_layout(centers_px: np.ndarray, pitch_px: float, dk: float, p0: np.ndarray, step: float, size: int):
    """Where plane ``dk`` samples the EIs: output index ``j`` (along x or y) of EI ``n`` samples it at EI index
    ``start[n] - rate * j``.

    Returns
    -------
    start, rate, first, count
        (N, 2) float64 ``start``; the ``rate`` (EI pixels per output pixel, the same along x and y); (N, 2) int64
        ``first``: the first output index whose sample lies on the EI; ``count``: how many output indices from
        there every EI covers.
    """
    start = dk / pitch_px * (centers_px - p0) + size // 2
    rate = dk * step / pitch_px
    first = np.ceil(np.minimum(start, start - (size - 1)) / rate if rate > 0 else start / rate).astype(np.int64)
    return start, rate, first, int(np.floor((size - 1) / abs(rate))) + 1


def _sampling_matrices(start: np.ndarray, first: np.ndarray, rate: float, count: int, size: int,
                       samples_first: bool) -> np.ndarray:
    """Matrices that resample each EI along one axis at the samples ``t < count`` of :func:`_plane_layout`
    (``x_t = start - rate * (first + t)``, all in (-1, size - 1]).

    Returns
    -------
    ndarray of float32
        The Lanczos taps ``K(k - x_t)`` of EI index ``k`` for sample ``t`` (taps off the EI dropped: the aperture is
        0 there): (N, count, S) if ``samples_first`` (``B @ E`` resamples the rows) else (N, S, count) (``E @ B``
        resamples the columns); a strided view.
    """
    n = len(start)
    x = start[:, None] - rate * (first[:, None] + np.arange(count)[None, :])
    fl = np.floor(x)
    w = _TABLE[np.minimum((x - fl) * _PHASES, _PHASES - 1).astype(np.intp)]  # (N, count, T)
    # Flat indices into EIs padded by _LOBES on either side, so that every tap has a place and none collide: tap t
    # of sample j sits at padded index floor(x_j) + 1 + t.
    padded = size + 2 * _LOBES
    nn, tt, kk = np.arange(n)[:, None], np.arange(count)[None, :], fl.astype(np.intp) + 1
    taps = np.arange(2 * _LOBES)
    if samples_first:
        b = np.zeros((n, count, padded), np.float32)
        b.reshape(-1)[(((nn * count + tt) * padded + kk)[..., None] + taps).reshape(-1)] = w.reshape(-1)
        return b[:, :, _LOBES:_LOBES + size]
    b = np.zeros((n, padded, count), np.float32)
    b.reshape(-1)[(((nn * padded + kk) * count + tt)[..., None] + taps * count).reshape(-1)] = w.reshape(-1)
    return b[:, _LOBES:_LOBES + size, :]


def refocus(eis: ElementalImages, disparities_px: Any, *, step_px: float | None = None,
            device: str = "auto", variance: bool = False) -> RefocusedStack:
    """Shift-and-sum refocusing of the EIs into one image per disparity plane, on one object grid.

    Parameters
    ----------
    eis : ElementalImages
        From :func:`extract_elemental_images`.
    disparities_px : (K,) array_like
        Disparity of each plane (pixels of EI-local shift per pitch), strictly monotonic, e.g. K = 32 to 128
        values evenly spaced over the measuring range (``np.linspace(d_min, d_max, K)``).
    step_px : float, optional
        Output sampling of the object, in sensor pixels at the intermediate image (``xi`` units, see
        :class:`RefocusedStack`). Default ``pitch_px / max|d|``: the finest sampling any plane holds.
    device : {'auto', 'cpu', 'numpy', 'cuda'}
        'numpy' is the NumPy implementation; 'cpu' and 'cuda' run the same sums with torch on that device;
        'auto' takes 'cuda' when torch sees a GPU, else 'numpy'.
    variance : bool
        Also the variance across the views (``RefocusedStack.variance``), about twice the time. ``stack`` is then
        the mean of the views' resampled samples weighted by their resampled apertures (where a point has all its
        views the same as without, to 0.1 % RMS of the texture's contrast).

    Returns
    -------
    RefocusedStack

    Notes
    -----
    Plane ``d'`` at the object point ``P = c_ref - xi`` (sensor pixels at the intermediate image) is

        R(P) = sum_n w(u_n) E_n(u_n) / sum_n w(u_n),    u_n = (d' / pitch) (c_n - P),

    the EIs' samples of the point as seen from lens ``n`` if it lay at disparity ``d'``; the object grid is the same
    for every plane, so a point's focus curve lies at one pixel. Each EI is resampled once, directly at its
    ``u_n`` (separable Lanczos-3, as two batched matrix products per plane), and the patches are summed on the
    output grid. The focus curves of these light fields vary by a few per cent over the whole range, so an
    interpolation whose attenuation depends on the plane (a canvas of whole-pixel shifts resampled per plane, as
    in a first version, with cubic taps) moved the focus peaks by up to 10 um; resampling each EI once, at phases
    that differ between the EIs, does not.

    References
    ----------
    [1]_ (computational integral imaging reconstruction), [2]_ Sect. 2.1, [3]_ Sect. III-D.
    """
    d = _check_disparities(disparities_px)
    if not isinstance(variance, (bool, np.bool_)):
        raise ValueError(f"variance must be True or False, got {variance!r}")
    if device not in ("auto", "cpu", "numpy", "cuda"):
        raise ValueError(f"device must be 'auto', 'cpu', 'numpy' or 'cuda', got {device!r}")
    if device == "auto":
        device = "cuda" if _cuda_available() else "numpy"
    pitch = eis.pitch_px
    step = pitch / float(np.abs(d).max()) if step_px is None else float(step_px)
    if not (np.isfinite(step) and step > 0):
        raise ValueError(f"step_px must be a positive number, got {step_px!r}")
    # Object grid: the part every plane covers (elsewhere a focus curve would be cut off); P grows with the index.
    edge = eis.radius_px * pitch / float(np.abs(d).max())
    p_lo, p_hi = eis.centers_px.min(axis=0) - edge, eis.centers_px.max(axis=0) + edge
    wo, ho = (np.floor((p_hi - p_lo) / step) + 1).astype(np.int64)
    p0 = p_hi - step * np.array([wo - 1, ho - 1], np.float64)
    # (N, S rows, C channels, S columns): the rows are resampled for all channels in one matrix product. Channels:
    # weighted samples and weights; with the variance, samples and weights, whose moments are taken per EI
    # (_view_moments): resampling squared EIs instead would add the spread of the samples under the kernel, which
    # depends on each EI's sampling phase and so on the plane.
    first = eis.images if variance else eis.images * eis.aperture
    values = np.stack([first, np.broadcast_to(eis.aperture, eis.images.shape)], axis=2)
    run = _refocus_numpy if device == "numpy" else _refocus_torch
    stack, views = run(values, eis, d, p0, step, (ho, wo), device, variance)
    var = None
    if variance:
        stack, second, spread = stack[:, 0], stack[:, 1], stack[:, 2]
        # E[x^2] - E[x]^2 in float32: cancellation leaves ~1e-7 of the squared level, below the sensor noise.
        var = np.maximum(second - stack * stack, 0.0, out=second)
        # Unbiased for weighted samples: the plain weighted variance of noise is sigma^2 (1 - sum w^2 / (sum w)^2),
        # smaller where fewer views carry the weight, and their number falls with the plane's disparity (flat
        # planes measured +0.8..+1.2 um high without the factor, +0.4..+0.8 um with it).
        var /= np.maximum(1.0 - spread, 1e-3)
    return RefocusedStack(stack=stack, disparity_px=d, views=views, xi_origin_px=eis.reference_px - p0, step_px=step,
                          reference_px=eis.reference_px, pitch_px=pitch, full_views=_full_views(views, pitch / step),
                          variance=var)


def _full_views(views: np.ndarray, pitch_out: float) -> float:
    """The smallest views of a point with all its lenses around it.

    The views ripple over a lattice cell by a few per cent (set by the aperture, the packing and the footprint:
    +-1 % at a = 5 f, +-4 % at a = 4 f). Their minimum over a disc that holds a whole cell (radius 0.75 pitch) is
    the same in every cell inside the array and lower near its border or a dead lenslet; the 90th percentile of that
    minimum over the grid is the value inside.
    """
    import cv2

    r = max(1, int(round(0.75 * pitch_out)))
    disc = (np.hypot(*np.mgrid[-r:r + 1, -r:r + 1]) <= r).astype(np.uint8)
    return float(np.percentile(cv2.erode(views, disc, borderType=cv2.BORDER_CONSTANT, borderValue=0.0), 90))


def _view_moments(patches: Any, out: Any, multiply: Any = np.multiply) -> Any:
    """(N, count, 4, count) contributions ``(w' s, w' s^2, w'^2, w')`` of resampled EIs given as (N, count, 2,
    count) ``(s = L(E), w' = L(w))`` (``L`` the resampling), written into ``out``: each view's sample weighted by its
    resampled aperture, both moments of one weighted set of samples, and the squared weights for the unbiased
    variance. ``multiply``: ``np.multiply`` or ``torch.mul`` (writing into ``out`` halves the time of temporaries).
    """
    w = patches[:, :, 1:2]
    multiply(patches, w, out=out[:, :, 0:3:2])
    multiply(out[:, :, 0:1], patches[:, :, 0:1], out=out[:, :, 1:2])
    out[:, :, 3] = patches[:, :, 1]
    return out


def _padding(first: np.ndarray, count: int, out_shape: tuple[int, int]):
    """Margins (x, y) and shape (rows, columns) of an accumulator that holds every (count x count) patch placed at
    ``first`` (x, y): EIs at the border of the object grid reach beyond it."""
    ho, wo = out_shape
    px, py = (max(0, -int(v)) for v in first.min(axis=0))
    return (px, py), (max(ho, int(first[:, 1].max()) + count) + py, max(wo, int(first[:, 0].max()) + count) + px)


def _cuda_available() -> bool:
    try:
        import torch
    except ImportError:  # torch is a dependency, but the NumPy path does not need it
        return False
    return bool(torch.cuda.is_available())


def _refocus_numpy(values: np.ndarray, eis: ElementalImages, d: np.ndarray, p0: np.ndarray, step: float,
                   out_shape: tuple[int, int], device: str, variance: bool) -> tuple[np.ndarray, np.ndarray]:
    """Returns the (K, H, W) normalised sums (with the variance (K, 3, H, W): the two moments and
    ``sum w^2 / (sum w)^2``) and the views."""
    ho, wo = out_shape
    n, size, nc = values.shape[:3]
    na = 4 if variance else nc  # summed channels
    rows = values.reshape(n, size, nc * size)
    stack = np.zeros((len(d), na - 1, ho, wo), np.float32)
    views = np.full((ho, wo), np.inf, np.float32)

    def accumulate(part: slice, start, rate, first, count, pad, shape) -> np.ndarray:
        bx = _sampling_matrices(start[part, 0], first[part, 0], rate, count, size, samples_first=False)
        by = _sampling_matrices(start[part, 1], first[part, 1], rate, count, size, samples_first=True)
        m = len(bx)
        # (N, count rows, C channels, count columns): resample the rows of all channels, then the columns.
        patches = np.matmul(np.matmul(by, rows[part]).reshape(m, nc * count, size), bx).reshape(m, count, nc, count)
        if variance:
            patches = _view_moments(patches, np.empty((m, count, 4, count), np.float32))
        acc = np.zeros((shape[0], na, shape[1]), np.float32)
        for x0, y0, patch in zip(first[part, 0] + pad[0], first[part, 1] + pad[1], patches):
            acc[y0:y0 + count, :, x0:x0 + count] += patch
        return acc

    # The matrix products of many small matrices run on one core each; half of the EIs go to a second core (the
    # patch sums hold the GIL, the products and the matrix set-up release it).
    halves = (slice(0, n // 2), slice(n // 2, n))
    with ThreadPoolExecutor(max_workers=1) as pool:
        for k, dk in enumerate(d):
            start, rate, first, count = _plane_layout(eis.centers_px, eis.pitch_px, dk, p0, step, size)
            (px, py), shape = _padding(first, count, out_shape)
            other = pool.submit(accumulate, halves[1], start, rate, first, count, (px, py), shape)
            acc = accumulate(halves[0], start, rate, first, count, (px, py), shape)
            acc += other.result()
            den = acc[py:py + ho, na - 1, px:px + wo]
            np.divide(acc[py:py + ho, :na - 1, px:px + wo].transpose(1, 0, 2), den, out=stack[k], where=den > 1e-3)
            if variance:
                np.divide(stack[k, 2], den, out=stack[k, 2], where=den > 1e-3)
            np.minimum(views, den, out=views)
    return (stack[:, 0] if na == 2 else stack), np.maximum(views, 0.0)


def _refocus_torch(values: np.ndarray, eis: ElementalImages, d: np.ndarray, p0: np.ndarray, step: float,
                   out_shape: tuple[int, int], device: str, variance: bool) -> tuple[np.ndarray, np.ndarray]:
    import torch

    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' was asked for, but torch sees no CUDA device")
    dev = torch.device(device)
    ho, wo = out_shape
    n, size, nc = values.shape[:3]
    na = 4 if variance else nc  # summed channels
    rows = torch.from_numpy(np.ascontiguousarray(values).reshape(n, size, nc * size)).to(dev)
    stack = torch.zeros((len(d), na - 1, ho, wo), dtype=torch.float32, device=dev)
    views = torch.full((ho, wo), float("inf"), dtype=torch.float32, device=dev)
    channel = torch.arange(na, device=dev)[None, None, :, None]
    for k, dk in enumerate(d):
        start, rate, first, count = _plane_layout(eis.centers_px, eis.pitch_px, dk, p0, step, size)
        bx = _sampling_matrices(start[:, 0], first[:, 0], rate, count, size, samples_first=False)
        by = _sampling_matrices(start[:, 1], first[:, 1], rate, count, size, samples_first=True)
        tbx = torch.from_numpy(np.ascontiguousarray(bx)).to(dev)
        tby = torch.from_numpy(np.ascontiguousarray(by)).to(dev)
        patches = torch.bmm(torch.bmm(tby, rows).reshape(n, nc * count, size), tbx)  # (N, count * C, count)
        if variance:
            patches = _view_moments(patches.view(n, count, nc, count),
                                    torch.empty((n, count, 4, count), dtype=torch.float32, device=dev), torch.mul)
        (px, py), (hp, wp) = _padding(first, count, out_shape)
        span = torch.arange(count, device=dev)
        r = torch.from_numpy(first[:, 1] + py).to(dev)[:, None, None, None] + span[None, :, None, None]
        c = torch.from_numpy(first[:, 0] + px).to(dev)[:, None, None, None] + span[None, None, None, :]
        acc = torch.zeros(hp * na * wp, dtype=torch.float32, device=dev)
        acc.index_add_(0, ((r * na + channel) * wp + c).reshape(-1), patches.reshape(-1))
        acc = acc.reshape(hp, na, wp)[py:py + ho, :, px:px + wo]
        num, den = acc[:, :na - 1].transpose(0, 1), acc[:, na - 1]
        ok = den > 1e-3
        safe = torch.where(ok, den, torch.ones_like(den))
        stack[k] = torch.where(ok, num / safe, stack[k])
        if variance:
            stack[k, 2] = torch.where(ok, stack[k, 2] / safe, stack[k, 2])
        views = torch.minimum(views, den)
    out = stack[:, 0] if na == 2 else stack
    return out.cpu().numpy(), views.clamp(min=0.0).cpu().numpy()
