"""Elemental images and digital refocusing by shift-and-sum.

Model (integral imaging; seed 001 Sect. 2.1 and Fig. 1). Lenslet ``n`` at sensor position ``c_n`` records an
elemental image (EI) ``E_n(u)``, ``u`` measured from ``c_n`` in sensor pixels. A surface point whose disparity is
``d`` (the shift of the point between EIs one pitch apart, in pixels) appears in EI ``n`` at
``u_n = a + d q_n`` with ``q_n = (c_n - c_ref) / pitch_px`` the lens position in pitches relative to a reference
lens. Refocusing at the plane of disparity ``d`` therefore sums every EI shifted back by ``d q_n``::

    R_d(y) = sum_n M_n(y + d q_n) E_n(y + d q_n) / sum_n M_n(y + d q_n)

where ``M`` is the EI's valid aperture: the points of disparity ``d`` add up in register at their position
``y = a`` and the others are spread out. ``y`` is a common canvas (EI-local pixels of the reference lens) for every
plane, so a point's focus curve over the stack lies at one canvas pixel and shape from focus applies directly. The
shifts are sub-pixel (bilinear, which also weights the aperture's edge) and the sum is normalised by the overlap.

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
    xi_origin_px, step_px
        Pixel ``[i, j]`` is the object point ``xi = xi_origin_px - step_px * (j, i)``, where ``xi = c_ref - M X`` in
        sensor pixels (``X`` the lateral object position, ``M`` the objective's magnification). The EIs are
        inverted; the grid runs the other way so that the images stand upright (x grows with the column).
    reference_px
        (2,) sensor position ``c_ref`` of the reference lens.
    pitch_px
        Lattice pitch.
    """

    stack: np.ndarray
    disparity_px: np.ndarray
    views: np.ndarray
    xi_origin_px: np.ndarray
    step_px: float
    reference_px: np.ndarray
    pitch_px: float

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


def _keys_weights(f: np.ndarray) -> np.ndarray:
    """(..., 4) cubic-convolution weights (Keys, a = -0.5) of the taps at -1, 0, 1, 2 for sub-pixel phase f."""
    a = -0.5
    x = np.stack([1 + f, f, 1 - f, 2 - f], axis=-1)
    near = ((a + 2) * x - (a + 3)) * x * x + 1
    far = ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
    return np.where(x <= 1, near, far).astype(np.float32)


def _plane_layout(eis: ElementalImages, d: float, origin: np.ndarray):
    """Integer canvas offsets (N, 2, x then y) of the shifted EIs and their tap weights (N, 2, 4) for plane d.

    Canvas pixel y samples EI index ``y + s + half`` (s = d q_n). Bilinear taps would blur each EI by an amount
    that depends on its sub-pixel phase, which favours planes where the shifts happen to be whole pixels; the
    cubic-convolution taps pass the band an EI carries nearly unchanged at every phase.
    """
    half = eis.images.shape[1] // 2
    s = d * eis.q
    fl = np.floor(s)
    # Shifted pixel k' takes taps k' .. k' + 3 of the EI, centred between k' + 1 and k' + 2.
    return (-fl - half - origin + 1).astype(np.int64), _keys_weights(s - fl)


def _banded(w: np.ndarray, size: int) -> np.ndarray:
    """(N, 4) tap weights -> (N, S, S-3) matrices B with ``(E @ B)[:, k] = sum_t w[t] E[:, k + t]``."""
    m = size - 3
    band = np.zeros((len(w), size, m), np.float32)
    k = np.arange(m)
    for t in range(4):
        band[:, k + t, k] = w[:, t, None]
    return band


def _shift_numpy(values: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(N, C, S, S) -> (N, C, S-3, S-3): each EI resampled with its own 4-tap weights along x, then y.

    As two batched matrix products (``Wy^T E Wx``), which stream the data twice instead of eight times.
    """
    n, c, size, _ = values.shape
    along_x = np.matmul(values.reshape(n, c * size, size), _banded(w[:, 0], size)).reshape(n, c, size, size - 3)
    return np.matmul(_banded(w[:, 1], size).transpose(0, 2, 1)[:, None], along_x)


def refocus(eis: ElementalImages, disparities_px: Any, *, step_px: float | None = None,
            device: str = "auto") -> RefocusedStack:
    """Shift-and-sum refocusing of the EIs into one image per disparity plane.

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

    Returns
    -------
    RefocusedStack

    Notes
    -----
    On the canvas ``y`` a plane of disparity ``d'`` shows the scene magnified by ``d / d'`` around each point of
    disparity ``d``, so a focus measure would favour the planes of small disparity (finer-looking texture). Each
    plane is therefore resampled at ``y = (d' / pitch) xi`` on one object grid ``xi`` (cubic), where only the
    defocus differs between planes.

    References
    ----------
    [1]_ (computational integral imaging reconstruction), [2]_ Sect. 2.1, [3]_ Sect. III-D.
    """
    d = _check_disparities(disparities_px)
    if device not in ("auto", "cpu", "numpy", "cuda"):
        raise ValueError(f"device must be 'auto', 'cpu', 'numpy' or 'cuda', got {device!r}")
    if device == "auto":
        device = "cuda" if _cuda_available() else "numpy"
    size = eis.images.shape[1]
    half = size // 2
    pitch = eis.pitch_px
    step = pitch / float(np.abs(d).max()) if step_px is None else float(step_px)
    if not (np.isfinite(step) and step > 0):
        raise ValueError(f"step_px must be a positive number, got {step_px!r}")
    # Canvas: every y with y + d q_n inside some EI for some plane; object grid: its union over the planes.
    ext = np.concatenate([-dk * eis.q for dk in d])
    lo = np.floor(ext.min(axis=0)) - half - 1
    hi = np.ceil(ext.max(axis=0)) + half + 1
    wc, hc = (hi - lo + 1).astype(np.int64)
    # Object grid: the part every plane covers (elsewhere a focus curve would be cut off).
    q_lo, q_hi = (-eis.q).min(axis=0), (-eis.q).max(axis=0)
    edge = eis.radius_px * pitch / float(np.abs(d).max())
    xi0, xi1 = pitch * q_lo - edge, pitch * q_hi + edge  # xi = (pitch / d) (-d q): the same for either sign
    wo, ho = (np.floor((xi1 - xi0) / step) + 1).astype(np.int64)
    # Plane d samples the canvas at index (d / pitch) (xi0 + step * j) - lo: one affine map per plane.
    maps = [np.array([[dk * step / pitch, 0.0, dk * xi0[0] / pitch - lo[0]],
                      [0.0, dk * step / pitch, dk * xi0[1] / pitch - lo[1]]]) for dk in d]
    values = np.stack([eis.images * eis.aperture, np.broadcast_to(eis.aperture, eis.images.shape)], axis=1)
    if device == "numpy":
        stack, views = _refocus_numpy(values, eis, d, lo, (hc, wc), maps, (ho, wo))
    else:
        stack, views = _refocus_torch(values, eis, d, lo, (hc, wc), maps, (ho, wo), device)
    # Computed along +xi; handed out upright (along +X, i.e. -xi).
    last = xi0 + step * np.array([wo - 1, ho - 1], np.float64)
    return RefocusedStack(stack=np.ascontiguousarray(stack[:, ::-1, ::-1]), disparity_px=d,
                          views=np.ascontiguousarray(views[::-1, ::-1]), xi_origin_px=last, step_px=step,
                          reference_px=eis.reference_px, pitch_px=pitch)


def _cuda_available() -> bool:
    try:
        import torch
    except ImportError:  # torch is a dependency, but the NumPy path does not need it
        return False
    return bool(torch.cuda.is_available())


def _refocus_numpy(values: np.ndarray, eis: ElementalImages, d: np.ndarray, origin: np.ndarray,
                   shape: tuple[int, int], maps: list[np.ndarray], out_shape: tuple[int, int]
                   ) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    hc, wc = shape
    ho, wo = out_shape
    m = values.shape[2] - 3
    stack = np.empty((len(d), ho, wo), np.float32)
    views = np.full((ho, wo), np.inf, np.float32)
    acc = np.empty((2, hc, wc), np.float32)
    flags = cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP
    for k, dk in enumerate(d):
        offs, taps = _plane_layout(eis, dk, origin)
        shifted = _shift_numpy(values, taps)
        acc.fill(0.0)
        for (ox, oy), patch in zip(offs, shifted):
            acc[:, oy:oy + m, ox:ox + m] += patch
        num = cv2.warpAffine(acc[0], maps[k], (wo, ho), flags=flags, borderMode=cv2.BORDER_CONSTANT)
        den = cv2.warpAffine(acc[1], maps[k], (wo, ho), flags=flags, borderMode=cv2.BORDER_CONSTANT)
        ok = den > 1e-3
        stack[k] = 0.0
        np.divide(num, den, out=stack[k], where=ok)
        np.minimum(views, den, out=views)
    return stack, np.maximum(views, 0.0)


def _refocus_torch(values: np.ndarray, eis: ElementalImages, d: np.ndarray, origin: np.ndarray,
                   shape: tuple[int, int], maps: list[np.ndarray], out_shape: tuple[int, int], device: str
                   ) -> tuple[np.ndarray, np.ndarray]:
    import torch
    import torch.nn.functional as F

    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' was asked for, but torch sees no CUDA device")
    dev = torch.device(device)
    hc, wc = shape
    ho, wo = out_shape
    n, _, size, _ = values.shape
    m = size - 3
    v = torch.from_numpy(np.ascontiguousarray(values)).to(dev)
    local = torch.arange(m, device=dev)
    jj = torch.arange(wo, device=dev, dtype=torch.float64)
    ii = torch.arange(ho, device=dev, dtype=torch.float64)
    stack = torch.empty((len(d), ho, wo), dtype=torch.float32, device=dev)
    views = torch.full((ho, wo), float("inf"), dtype=torch.float32, device=dev)
    for k, dk in enumerate(d):
        offs, taps = _plane_layout(eis, dk, origin)
        wx = torch.from_numpy(_banded(taps[:, 0], size)).to(dev)
        wy = torch.from_numpy(_banded(taps[:, 1], size)).to(dev).transpose(1, 2)
        along_x = torch.bmm(v.reshape(n, 2 * size, size), wx).reshape(n, 2, size, m)
        shifted = torch.matmul(wy[:, None], along_x)
        o = torch.from_numpy(offs).to(dev)
        flat = ((o[:, 1, None, None] + local[None, :, None]) * wc + o[:, 0, None, None] + local[None, None, :])
        acc = torch.zeros((2, hc * wc), dtype=torch.float32, device=dev)
        acc.index_add_(1, flat.reshape(-1), shifted.permute(1, 0, 2, 3).reshape(2, -1))
        # Same affine resampling as cv2.warpAffine (cubic, a = -0.75), in grid_sample's [-1, 1] coordinates.
        a, tx, ty = maps[k][0, 0], maps[k][0, 2], maps[k][1, 2]
        gx = (2.0 * (a * jj + tx) / (wc - 1) - 1.0)[None, :].expand(ho, wo)
        gy = (2.0 * (a * ii + ty) / (hc - 1) - 1.0)[:, None].expand(ho, wo)
        grid = torch.stack([gx, gy], dim=-1)[None].to(torch.float32)
        res = F.grid_sample(acc.reshape(1, 2, hc, wc), grid, mode="bicubic", padding_mode="zeros",
                            align_corners=True)[0]
        ok = res[1] > 1e-3
        stack[k] = torch.where(ok, res[0] / torch.where(ok, res[1], torch.ones_like(res[1])),
                               torch.zeros_like(res[0]))
        views = torch.minimum(views, res[1])
    return stack.cpu().numpy(), views.clamp(min=0.0).cpu().numpy()
