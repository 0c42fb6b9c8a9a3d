"""Edge from focus: the heights of a sweep's edges, found once on a depth-invariant image (seed 002).

1. Average the stack: every point is in focus in some slice and blurred in the others by the same set of blurs,
   so the mean image is uniformly (depth-invariantly) smoothed and much less noisy than any slice ([1]_ eq. 6).
2. Sobel magnitude and direction of the mean image ([1]_ eq. 7), non-maximum suppression along the gradient.
3. Hysteresis with thresholds relative to the magnitude distribution ([1]_ Sect. 4), see
   :func:`edge_from_focus` for the exact convention.
4. At the edge points only, the slice of maximum Sobel focus measure ([1]_ eq. 4-5; here by default averaged
   over 3x3 pixels, see ``window``) and the vertex of the quadratic through it and its two neighbours
   ([1]_ Sect. 3.3).
5. Each edge point's focus curve is checked and given a 1-sigma height uncertainty
   (:func:`processing.uncertainty.peak_uncertainty`: the peak inside the sweep, its curvature against the
   sensor noise estimated from the stack, its prominence over the curve's floor and over its runner-up, which
   bound the chance that another slice won by noise). Heights are then made consistent along the contours: a
   robust weighted mean over the edge points within ``_CONTOUR_RADIUS`` pixels (the contour's own neighbours:
   a thin contour after non-maximum suppression, never the surface across it); points that disagree with their
   contour by more than the uncertainties allow, or whose uncertainty exceeds ``max_uncertainty_um``, are
   dropped.

References
----------
.. [1] F. Deng, J. Chen, J. Liu, Z. Zhang, J. Deng, K. S. M. Fung, E. Y. Lam, "An edge-from-focus approach to
       3D inspection and metrology", Proc. SPIE 9405, 94050E (2015).
.. [2] J. Canny, "A computational approach to edge detection", IEEE TPAMI 8 (1986) 679-698 (non-maximum
       suppression, hysteresis).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from processing.focus import check_window, focus_measure, intensity_scale
from processing.sff import DEFAULT_MAX_UNCERTAINTY_STEPS, FocusAccumulator, _PeakTracker, check_stack, check_z
from processing.uncertainty import SensorNoise, peak_uncertainty

_TAN_22_5 = np.float32(np.tan(np.pi / 8))
# Half side of the neighbourhood along a contour over which edge heights are made consistent: 5 x 5 pixels,
# about 5 points of a thin contour on either side.
_CONTOUR_RADIUS = 2
# A point further from its contour's robust mean than this many combined standard deviations is inconsistent.
_CONSISTENCY_SIGMAS = 3.0
# The three-point fit's own error on a focus curve that is not the fitted shape (a quadratic through the top of
# a bell-shaped curve, off-centre), in Z steps; fitted on the training textures of bench/realtex_data.py.
_MODEL_FLOOR_STEPS = 0.15


@dataclass
class EdgeResult:
    """Result of :func:`edge_from_focus`.

    Attributes
    ----------
    edges
        (H, W) bool edge map (after non-maximum suppression and hysteresis).
    depth_um
        (H, W) float32 height at the edge points that passed the checks (see :func:`edge_from_focus`), NaN
        elsewhere.
    uncertainty_um
        (H, W) float32 1-sigma height uncertainty of those points in µm, NaN elsewhere.
    rows, cols, z_um
        The 3D edge points: pixel row and column (int) and height in µm (float32) of every edge point with a
        height, in row-major order.
    mean_image
        (H, W) float32 depth-invariant image (the stack's mean, intensity units of the stack).
    magnitude
        (H, W) float32 Sobel gradient magnitude of ``mean_image``.
    thresholds
        ``(low, high)`` magnitudes used by the hysteresis.
    options
        The options used.
    """

    edges: np.ndarray
    depth_um: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    z_um: np.ndarray
    mean_image: np.ndarray
    magnitude: np.ndarray
    thresholds: tuple[float, float]
    options: dict[str, Any] = field(default_factory=dict)
    uncertainty_um: np.ndarray | None = None

    def points_um(self, px_um: float) -> np.ndarray:
        """(N, 3) float64 points ``(x, y, z)`` in µm, x = column * px_um, y = row * px_um."""
        if not (np.isfinite(px_um) and px_um > 0):
            raise ValueError(f"px_um must be a positive number, got {px_um!r}")
        return np.column_stack([self.cols * float(px_um), self.rows * float(px_um), self.z_um.astype(np.float64)])


def edge_from_focus(stack: np.ndarray | FocusAccumulator, z_um: Any = None, *, upper: float = 0.8,
                    lower: float = 0.4, window: int | None = None, interpolation: str = "quadratic",
                    max_uncertainty_um: float | None = None) -> EdgeResult:
    """Sparse 3D edges of a focus stack, or of a sweep accumulated with ``FocusAccumulator(edges=True)``.

    Parameters
    ----------
    stack : (K, H, W) ndarray of uint8, uint16, float32 or float64, or FocusAccumulator
        The focus stack, or an accumulator built with ``edges=True`` that has been fed the sweep (then ``z_um``
        must be None: the accumulator knows its heights). Both give identical results.
    z_um : (K,) array_like of float
        Stage heights in µm, strictly monotonic, not necessarily uniform.
    upper, lower : float in (0, 1), lower < upper
        Hysteresis thresholds as fractions of the magnitude distribution ([1]_ Sect. 4: 0.8 and 0.4). The
        convention, exactly: the thresholds are the ``upper`` and ``lower`` quantiles of the gradient magnitude
        over all pixels of the image except the one-pixel border; a pixel that survives non-maximum
        suppression is a strong edge if its magnitude is >= the upper quantile (so at most 20 % of the pixels
        can be seeds), is never an edge if below the lower quantile (the weakest 40 % are non-edges), and
        in between is an edge if it is 8-connected through such pixels to a strong edge.
    window : int, default 3 (for an accumulator: its ``edge_window``)
        Odd side of the box over which the Sobel focus measure is averaged at each edge point. [1]_ uses the
        point alone (``window=1``); a 3x3 mean halves the height noise of the edge points in our simulations
        (docs/processing.md) while still measuring each edge where it is.
    interpolation : {'quadratic', 'gaussian'}, default 'quadratic'
        Sub-step model of the focus curve at each edge point ([1]_: quadratic through the maximum and its two
        neighbours).
    max_uncertainty_um : float, optional
        Edge points whose 1-sigma height uncertainty (after the contour consistency) exceeds this are dropped;
        default 0.75 of the median Z step, as in :func:`processing.sff.shape_from_focus`.

    Returns
    -------
    EdgeResult
        ``options['edge_points']`` counts the points of the edge map, ``options['dropped']`` those without a
        height by reason: ``'range'`` (peak at the first or last slice, or a flat curve), ``'uncertain'``
        (uncertainty above ``max_uncertainty_um``), ``'contour'`` (inconsistent with its contour).

    Raises
    ------
    ValueError
        For a bad stack or ``z_um`` (as :func:`processing.sff.shape_from_focus`), thresholds outside (0, 1) or
        not ordered, an unknown interpolation, a ``max_uncertainty_um`` that is not a positive number, or an
        accumulator without ``edges=True`` or with ``z_um``.
    """
    if not (0.0 < lower < upper < 1.0):
        raise ValueError(f"need 0 < lower < upper < 1, got lower={lower!r}, upper={upper!r}")
    if interpolation not in ("quadratic", "gaussian"):
        raise ValueError(f"interpolation must be 'quadratic' or 'gaussian', got {interpolation!r}")
    if isinstance(stack, FocusAccumulator):
        if window is not None and window != stack.edge_window:
            raise ValueError(f"window {window!r} differs from the accumulator's edge_window {stack.edge_window}")
        window = stack.edge_window
    window = check_window(3 if window is None else window)
    if max_uncertainty_um is not None and (isinstance(max_uncertainty_um, bool) or not isinstance(
            max_uncertainty_um, (int, float, np.integer, np.floating)) or not max_uncertainty_um > 0):
        raise ValueError(f"max_uncertainty_um must be a positive number of µm or None, got {max_uncertainty_um!r}")

    if isinstance(stack, FocusAccumulator):
        if z_um is not None:
            raise ValueError("z_um must be None for an accumulator: it holds the heights of its slices")
        acc = stack
        if not acc.edges:
            raise ValueError("the accumulator was built without edges=True, so it has no edge focus data")
        z = acc._checked_z()
        mean_image = (acc._image_sum * (1.0 / z.size)).astype(np.float32, copy=False)
        edges, magnitude, thresholds = _detect_edges(mean_image, upper, lower)
        flat = np.flatnonzero(edges)
        full = acc._edge
        tracker = _PeakTracker((flat.size,), 1, None, keep_sum=True, runner_up=True)
        tracker.count = full.count
        for name in ("best", "index", "total", "second"):
            setattr(tracker, name, getattr(full, name).ravel()[flat])
        tracker.around = {d: v.ravel()[flat] for d, v in full.around.items()}
        noise, dtype = acc._noise, acc._dtype
    else:
        check_stack(stack)
        z = check_z(z_um, stack.shape[0])
        mean_image = (_stack_sum(stack) * (1.0 / z.size)).astype(np.float32, copy=False)
        edges, magnitude, thresholds = _detect_edges(mean_image, upper, lower)
        flat = np.flatnonzero(edges)
        noise, dtype = SensorNoise(), stack.dtype
        # The accumulator's running winner-take-all, on the edge points only, fed with the same whole-frame
        # focus measures (computed two slices at a time: cv2 releases the GIL): the values agree to the bit.
        tracker = _PeakTracker((flat.size,), 1, None, keep_sum=True, runner_up=True)
        if flat.size:
            with ThreadPoolExecutor(max_workers=2) as pool:
                for image, scores in zip(stack, pool.map(
                        lambda im: focus_measure(im, "tenengrad", window).ravel()[flat], stack)):
                    tracker.add(scores, None)
                    noise.add(image)
    dz_um = float(np.median(np.abs(np.diff(z))))
    limit = DEFAULT_MAX_UNCERTAINTY_STEPS * dz_um if max_uncertainty_um is None else float(max_uncertainty_um)
    options = dict(upper=upper, lower=lower, window=window, interpolation=interpolation, max_uncertainty_um=limit)
    depth, sigma, dropped = _edge_heights(tracker, flat, edges, mean_image, noise, dtype, z, window, interpolation,
                                          limit)
    options.update(edge_points=int(flat.size), dropped=dropped)
    depth_map = np.full(edges.shape, np.nan, np.float32)
    depth_map.ravel()[flat] = depth
    sigma_map = np.full(edges.shape, np.nan, np.float32)
    sigma_map.ravel()[flat] = sigma
    ok = np.isfinite(depth)
    found = flat[ok]
    rows, cols_ = np.divmod(found, edges.shape[1])
    return EdgeResult(edges=edges, depth_um=depth_map, rows=rows, cols=cols_, z_um=depth[ok],
                      mean_image=mean_image, magnitude=magnitude, thresholds=thresholds, options=options,
                      uncertainty_um=sigma_map)


def _edge_heights(tracker: _PeakTracker, flat: np.ndarray, edges: np.ndarray, mean_image: np.ndarray,
                  noise: SensorNoise, dtype: np.dtype, z: np.ndarray, window: int, interpolation: str,
                  limit_um: float) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Heights and uncertainties of the edge points (NaN where dropped), and the counts of dropped points.

    The consistency along contours: for each point, the edge points within ``_CONTOUR_RADIUS`` pixels,
    weighted by ``1 / sigma^2``; their weighted mean, then again over those that lie within
    ``_CONSISTENCY_SIGMAS`` combined sigmas of their own neighbourhood's mean (one reweighting step makes it
    robust to the few wrong peaks that the uncertainty did not catch). A point that is not within that band of
    its contour's mean is dropped; the others take the robust mean, with the uncertainty of that mean plus the
    agreeing points' scatter and the fit's model floor ``_MODEL_FLOOR_STEPS``.
    """
    if flat.size == 0:
        return np.zeros(0, np.float32), np.zeros(0, np.float32), dict(range=0, uncertain=0, contour=0)
    depth, _, ok = tracker.locate(z, interpolation)
    range_um = float(abs(z[-1] - z[0]))
    noise_var = noise.variance(mean_image.ravel()[flat])
    u = peak_uncertainty(tracker.best, tracker.around[-1], tracker.around[1], tracker.total,
                         tracker.count, noise_var, second=tracker.second, measure="tenengrad", window=window, factor=1,
                         intensity_scale=intensity_scale(dtype), spacing_um=float(np.median(np.abs(np.diff(z)))),
                         range_um=range_um, gaussian=interpolation == "gaussian")
    sigma = np.where(ok, u["sigma_um"], np.inf).astype(np.float32, copy=False)
    # sums over the edge points within the neighbourhood, as box filters over maps that are zero off the edges;
    # heights in Z steps from the sweep's middle, so that float32 squares (<= 1e4) keep the scatter to 1e-3 steps^2
    h, w = edges.shape
    size = (2 * _CONTOUR_RADIUS + 1,) * 2
    dz_um = float(np.median(np.abs(np.diff(z))))
    mid = 0.5 * (z[0] + z[-1])
    zs = np.where(ok, (depth - mid) / dz_um, 0.0).astype(np.float32, copy=False)
    var_own = np.where(ok, (sigma / dz_um) ** 2, np.inf).astype(np.float32, copy=False)
    height = np.zeros(h * w, np.float32)
    height[flat] = zs
    height = height.reshape(h, w)

    def sums(point_weight, moments=3):
        """Box sums of the weights, weighted heights and (moments=3) weighted squares at the edge points."""
        wmap = np.zeros(h * w, np.float32)
        wmap[flat] = point_weight
        wmap = wmap.reshape(h, w)
        wz = wmap * height
        maps = (wmap, wz, wz * height) if moments == 3 else (wmap, wz)
        return [cv2.boxFilter(a, cv2.CV_32F, size, normalize=False, borderType=cv2.BORDER_CONSTANT).ravel()[flat]
                for a in maps]

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        weight = 1.0 / (var_own + np.float32(1e-12))
        s0, s1 = sums(weight, moments=2)  # the first mean needs no scatter
        mean = s1 / s0
        # one reweighting step: the neighbours that lie within the band of their own neighbourhood's mean
        inlier = np.abs(zs - mean) <= _CONSISTENCY_SIGMAS * np.sqrt(var_own + 1.0 / s0)
        s0, s1, s2 = sums(weight * inlier)
        robust = s1 / s0
        scatter = np.maximum(s2 / s0 - robust * robust, 0.0)
        # a weighted mean's variance is 1 / sum(w) for independent errors; neighbouring edge points share most
        # of their focus window and their bias, so the scatter of one point about the mean stays in
        var_mean = 1.0 / s0 + scatter + np.float32(_MODEL_FLOOR_STEPS**2)
        own = np.abs(zs - robust) <= _CONSISTENCY_SIGMAS * np.sqrt(var_own + var_mean)
        var_mean = np.where(s0 > 0, var_mean, np.inf)
    robust = robust * dz_um + mid
    var_mean = var_mean * dz_um**2
    final_sigma = np.sqrt(var_mean).astype(np.float32, copy=False)
    certain = final_sigma <= limit_um
    uncertain = ok & ~certain
    inconsistent = ok & certain & ~own
    keep = ok & certain & own
    dropped = dict(range=int(np.count_nonzero(~ok)), uncertain=int(np.count_nonzero(uncertain)),
                   contour=int(np.count_nonzero(inconsistent)))
    return (np.where(keep, robust, np.nan).astype(np.float32, copy=False),
            np.where(keep, final_sigma, np.nan).astype(np.float32, copy=False), dropped)


def _stack_sum(stack: np.ndarray) -> np.ndarray:
    """Sum over the slices as float64, exact for integer stacks: the value the accumulator's float64 running sum
    reaches, so batch and accumulator agree on the mean image."""
    if stack.dtype == np.uint8:
        # uint16 holds 257 slices of 255 and sums three times faster than uint32
        return stack.sum(axis=0, dtype=np.uint16 if stack.shape[0] <= 257 else np.uint32).astype(np.float64)
    if stack.dtype == np.uint16:
        return stack.sum(axis=0, dtype=np.uint64).astype(np.float64)
    total = np.zeros(stack.shape[1:], np.float64)
    for image in stack:
        cv2.accumulate(image, total)
    return total


def _detect_edges(image: np.ndarray, upper: float, lower: float) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Sobel magnitude, non-maximum suppression and quantile hysteresis ([1]_ Sect. 3.2 steps 2-4)."""
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3)
    mag = cv2.magnitude(gx, gy)
    lo, hi = _quantiles(np.ascontiguousarray(mag[1:-1, 1:-1]), lower, upper)
    if not hi > 0:
        # A flat image: no magnitude anywhere, so no edge; quantiles of zeros would make every pixel one.
        return np.zeros(image.shape, bool), mag, (lo, hi)
    keep = _non_maximum_suppression(mag, gx, gy)
    weak = keep & (mag >= lo)
    strong = keep & (mag >= hi)
    n, labels = cv2.connectedComponents(weak.view(np.uint8), connectivity=8)
    seeded = np.zeros(n, bool)
    seeded[labels[strong]] = True
    seeded[0] = False
    return seeded[labels], mag, (lo, hi)


_QUANTILE_BINS = 65536


def _quantiles(values: np.ndarray, lower: float, upper: float) -> tuple[float, float]:
    """The ``lower`` and ``upper`` quantiles of non-negative ``values``, from a 65536-bin histogram over
    [0, max]: each is the lower edge of the first bin at which the cumulative count reaches the fraction, so it
    is within max/65536 below the exact order statistic (a full sort costs four times as long)."""
    top = float(values.max())
    if not top > 0:
        return 0.0, 0.0
    span = top * (1.0 + 1e-6)  # calcHist's upper bound is exclusive
    hist = cv2.calcHist([values], [0], None, [_QUANTILE_BINS], [0.0, span]).ravel()
    cumulative = np.cumsum(hist)
    bins = np.searchsorted(cumulative, [lower * values.size, upper * values.size])
    lo, hi = (float(b) * span / _QUANTILE_BINS for b in bins)
    return lo, hi


# Neighbour pairs along the four quantised gradient directions, as 3x3 dilation kernels: the dilation gives the
# larger of the two neighbours in one cv2 pass.
_NMS_KERNELS = {name: np.array(k, np.uint8) for name, k in {
    "horizontal": [[0, 0, 0], [1, 0, 1], [0, 0, 0]],
    "vertical": [[0, 1, 0], [0, 0, 0], [0, 1, 0]],
    "down_right": [[1, 0, 0], [0, 0, 0], [0, 0, 1]],
    "up_right": [[0, 0, 1], [0, 0, 0], [1, 0, 0]],
}.items()}


def _non_maximum_suppression(mag: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Pixels whose magnitude is >= both neighbours along the gradient direction, quantised to 0/45/90/135
    degrees ([2]_). An exact tie keeps both pixels. The one-pixel border is never an edge: its Sobel values are
    extrapolated. (cv2 masks of 0/255 throughout: a few passes over uint8 instead of numpy's bool temporaries.)
    """
    ax, ay = cv2.absdiff(gx, 0.0), cv2.absdiff(gy, 0.0)
    horizontal = cv2.compare(ay, cv2.multiply(ax, float(_TAN_22_5)), cv2.CMP_LE)
    vertical = cv2.compare(ax, cv2.multiply(ay, float(_TAN_22_5)), cv2.CMP_LE)
    diag = cv2.bitwise_not(cv2.bitwise_or(horizontal, vertical))
    same_sign = cv2.compare(cv2.multiply(gx, gy), 0.0, cv2.CMP_GT)  # gradient towards +x+y or -x-y
    sectors = dict(horizontal=horizontal, vertical=vertical, down_right=cv2.bitwise_and(diag, same_sign),
                   up_right=cv2.bitwise_and(diag, cv2.bitwise_not(same_sign)))
    keep = np.zeros(mag.shape, np.uint8)
    for name, mask in sectors.items():
        is_max = cv2.compare(mag, cv2.dilate(mag, _NMS_KERNELS[name], borderType=cv2.BORDER_REPLICATE),
                             cv2.CMP_GE)
        cv2.bitwise_or(keep, cv2.bitwise_and(is_max, mask), dst=keep)
    cv2.bitwise_and(keep, cv2.compare(mag, 0.0, cv2.CMP_GT), dst=keep)
    keep[0, :] = keep[-1, :] = keep[:, 0] = keep[:, -1] = 0
    return keep > 0
