"""Shape from focus: a dense height map from a Z-sweep, batch or one slice at a time.

Pipeline (seed 000 Sect. III-D, seed 001 Sect. 2): focus measure of every slice, box aggregation, winner-take-all
over the slices, sub-step interpolation of the peak, all-in-focus image at the interpolated peak, a confidence
from the peakedness of the focus curve; then removal of outliers (points that stand off the locally continuous
surface) and of the points next to depth discontinuities, and guided filtering of the depth, guided by the
all-in-focus image (and the pixel coordinates) and weighted by the confidence. Every point gets a 1-sigma height
uncertainty in µm from its focus curve's evidence and its neighbourhood (processing.uncertainty); points whose
own window is too weak are measured on a 4x coarser grid where that is reliable; a point is valid when its
uncertainty is within ``max_uncertainty_um``. Invalid points are NaN.

The accumulator keeps, per pixel, only the running maximum and the focus values and intensities of the slices
next to it, so memory is a few frames whatever the number of slices, and the batch call is the accumulator fed
slice by slice: both give bit-identical results.

References
----------
.. [1] S. Pertuz, D. Puig, M. A. Garcia, "Analysis of focus measure operators for shape-from-focus",
       Pattern Recognition 46 (2013) 1415-1432; and the SFF toolbox (``sff.m``, ``gauss3P``), whose three-point
       Gaussian uses the neighbours at +-2 slices.
.. [2] S. K. Nayar, Y. Nakagawa, "Shape from focus", IEEE TPAMI 16 (1994) 824-831, Sect. 5 (Gaussian
       interpolation of the focus curve).
.. [3] S. Gao, C. F. Cheung et al., "Multi-frame resolution-enhanced autostereoscopic system for on-machine 3D
       surface metrology" (seed 000), Sect. III-D: WTA, all-in-focus, guided filter, outlier removal.
.. [4] K. He, J. Sun, X. Tang, "Guided image filtering", IEEE TPAMI 35 (2013) 1397-1409.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from processing._box import box_mean
from processing.focus import MEASURES, check_image, check_window, focus_measure, intensity_scale
from processing.guided import guided_filter
from processing.uncertainty import (SensorNoise, coarse_focus, frame_log, peak_uncertainty, refined_uncertainty,
                                    window_stds)

INTERPOLATIONS = ("gaussian", "quadratic", "none")
AGGREGATIONS = ("box", "afva")
MAX_SLICES = int(np.iinfo(np.uint16).max)
# The coarse scale of the multi-scale aggregation: focus averaged over 4 x 4 cells and a 3 x 3 box on that grid
# (about 17 px square with the 5 px window), for points whose own window holds too little texture.
COARSE_FACTOR = 4
# The third and fourth scales: the whole dense pipeline once more on the slices area-averaged 2 x 2 (its focus
# window and coarse cells about 10 and 34 px of the frame), for points that neither of the first two measured. A
# smooth texture's contrast lies at low spatial frequencies, where the half-resolution Sobel sees it against half
# the noise. Only for frames whose half holds a coarse grid of at least 8 cells a side.
HALF_FACTOR = 2
_MIN_HALF_PX = 8 * COARSE_FACTOR
# A point measured on the half-resolution coarse grid (34 px cells) fills a finer scale's gap only when its
# uncertainty is within this share of max_uncertainty_um: on the training textures 0.9 % of those between 2/3 and 1
# of the limit were more than 2 Z steps off (wrong peaks on the grooves' flanks, the motorcycle map's jumps)
# against 0.2 % below; the other scales show no such rise near the limit.
HALF_COARSE_LIMIT = 2.0 / 3.0

# Focus values are floored here before the logarithm of the Gaussian fit: a perfectly flat, noiseless region has
# a focus of exactly 0, whose log would turn the fit into inf - inf.
_TINY = np.float32(1e-20)
# Regularisation of the coordinate channels of the refinement's guide, in px^2: small against the coordinate
# variance of any window (>= 2 px^2), so it only keeps windows with one or two valid points from exploding.
_PLANE_EPS_PX2 = 0.01
# Depth residual (in Z steps) that the refinement's guided filter regards as noise when it weighs windows by
# their fit; the results change little between 0.03 and 0.1 steps.
_RESIDUAL_FLOOR_STEPS = 0.05
# Default validity limit on the 1-sigma height uncertainty, in Z steps (see shape_from_focus).
DEFAULT_MAX_UNCERTAINTY_STEPS = 0.75

REJECTION_CODES: dict[int, tuple[str, str]] = {
    0: ("valid", "measured: a height and its uncertainty"),
    1: ("out_of_range", "focus peak at the first or last slice, standing out of the curve's floor: the surface lies "
                        "outside the sweep"),
    2: ("no_contrast", "uncertainty over max_uncertainty_um, mostly because the focus peak hardly stands out of "
                       "the noise (its curvature, or its height over the curve's floor): too little texture in focus"),
    3: ("multimodal", "uncertainty over max_uncertainty_um, mostly because the focus curve has a second peak more "
                      "than two slices from the first"),
    4: ("low_confidence", "confidence below min_confidence"),
    5: ("outlier", "more than outlier_steps Z steps off the 5 x 5 median of the heights around it"),
    6: ("discontinuity", "within half a focus window of a height jump of more than discontinuity_steps Z steps"),
    7: ("unconfirmed", "too few measured neighbours (under a quarter of its 5 x 5 box) to confirm or refine it"),
    8: ("inconsistent", "uncertainty over max_uncertainty_um after refinement: the heights in its focus window "
                        "spread, or its neighbourhood disagrees with it"),
}
"""Why a point of :class:`FocusResult` has no height (``FocusResult.rejection``): one code per decision of the
pipeline, the first that failed in its order (docs/processing.md has the same table)."""
REJECTION = {name: code for code, (name, _) in REJECTION_CODES.items()}


def rejection_counts(rejection: np.ndarray) -> dict[str, int]:
    """Number of points per reason of a rejection map (every name of ``REJECTION_CODES``, zeros included)."""
    counts = np.bincount(np.asarray(rejection, np.uint8).ravel(), minlength=256)
    return {name: int(counts[code]) for code, (name, _) in REJECTION_CODES.items()}


def check_z(z_um: Any, n_slices: int | None = None) -> np.ndarray:
    """Validate stage heights: 1-D, finite, strictly monotonic (either direction), >= 3 of them.

    Returns them as float64. ``n_slices``, if given, is the number of images they must match.
    """
    z = np.asarray(z_um)
    if z.dtype.kind not in "fiu":
        raise ValueError(f"z_um must be numeric, got dtype {z.dtype}")
    z = z.astype(np.float64)
    if z.ndim != 1:
        raise ValueError(f"z_um must be 1-D (one height per slice), got shape {z.shape}")
    if n_slices is not None and z.size != n_slices:
        raise ValueError(f"z_um has {z.size} heights but the stack has {n_slices} slices (K mismatch)")
    if z.size < 3:
        raise ValueError(f"need at least 3 slices to locate a focus peak, got {z.size}")
    if z.size > MAX_SLICES:
        raise ValueError(f"a sweep holds at most {MAX_SLICES} slices (the slice index is uint16), got {z.size}")
    if not np.isfinite(z).all():
        raise ValueError("z_um contains NaN or infinite heights")
    dz = np.diff(z)
    if (dz == 0).any():
        k = int(np.flatnonzero(dz == 0)[0])
        raise ValueError(f"z_um has duplicate heights (slices {k} and {k + 1} both at {z[k]} µm)")
    if not ((dz > 0).all() or (dz < 0).all()):
        raise ValueError("z_um must be strictly monotonic (all increasing or all decreasing)")
    return z


def check_stack(stack: Any) -> np.ndarray:
    """Validate a finite (K, H, W) uint8/uint16/float stack; return it unchanged."""
    return check_image(stack, "stack", 3)


def peak_offset(u_lo, u_hi, e_lo, e_hi):
    """Vertex of the parabola through (u_lo, e_lo), (0, 0), (u_hi, e_hi), as an offset from the middle point.

    ``u_*`` are the abscissae of the neighbours relative to the peak sample (any spacing, either sign) and ``e_*``
    their values minus the peak value (<= 0 at a winner-take-all peak). Works element-wise on arrays.

    Returns
    -------
    offset, ok
        The vertex abscissa and a bool mask that is False where the three points are collinear (flat curve),
        which has no vertex.
    """
    num = e_lo * u_hi * u_hi - e_hi * u_lo * u_lo
    den = 2 * (e_lo * u_hi - e_hi * u_lo)
    ok = den != 0
    with np.errstate(divide="ignore", invalid="ignore"):
        off = num / den
    off[~ok] = 0
    return off, ok


def slice_table(table: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``table[index]``: a per-slice value (float32 or uint8 table) at each pixel's slice ``index``.

    For a frame of a sweep of at most 256 slices this is ``cv2.LUT`` on the index as 8 bit, a vectorised lookup
    several times faster than numpy's gather with its conversion of the index to ``intp``; the values are the
    same.
    """
    if index.ndim == 2 and table.size <= 256:
        lut = np.zeros(256, table.dtype)
        lut[:table.size] = table
        return cv2.LUT(index.astype(np.uint8), lut)
    return np.take(table, index.astype(np.intp))


def locate_peak(index: np.ndarray, best: np.ndarray, around: dict[int, np.ndarray], z: np.ndarray,
                interpolation: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-step peak position from the winning slice and the focus values next to it.

    Element-wise on arrays of any shape, so the dense tracker (whole frames) and edge from focus (edge points
    only) share it and agree to the bit.

    Parameters
    ----------
    index, best
        Winning slice index and its focus value.
    around
        Focus value at ``index + d`` for ``d`` in ``-step..-1, 1..step`` (``step`` = 1 or 2).
    z
        (K,) stage heights of the slices.
    interpolation
        ``'gaussian'``, ``'quadratic'`` or ``'none'``.

    Returns
    -------
    depth, frac, ok
        Interpolated height (float32, units of ``z``, NaN where not ok), the signed fractional slice offset of
        the peak from ``index`` (for the intensity blend), and a mask that is False where the peak is at the
        first or last slice (the true focus may lie outside the sweep) or the focus curve is flat.
    """
    K, s = z.size, max(around)
    # Per-slice tables, gathered per pixel: positions relative to z[0] keep float32 exact enough for stage
    # coordinates far from zero.
    k = np.arange(K)
    kc = np.clip(k, 1, K - 2)
    # The wider +-step pair where both neighbours exist, else +-1 (Pertuz's toolbox clamps instead, which would
    # fit on the wrong side of the peak near the sweep ends).
    wide_t = (k >= s) & (k <= K - 1 - s)
    d_t = np.where(wide_t, s, 1)
    zr = z - z[0]
    z0_t = zr[kc]
    tables = dict(z0=z0_t, u_lo=zr[np.clip(kc - d_t, 0, K - 1)] - z0_t, u_hi=zr[np.clip(kc + d_t, 0, K - 1)] - z0_t,
                  step_hi=zr[kc + 1] - z0_t, step_lo=z0_t - zr[kc - 1])
    # A table that is the same for every slice (the spacings of a uniform sweep) is used as a scalar, which
    # spares a whole-frame gather and keeps the arithmetic the same for every pixel.
    at = {name: np.float32(t[0]) if name != "z0" and (t == t[0]).all() else slice_table(t.astype(np.float32), index)
          for name, t in tables.items()}
    interior = (index > 0) & (index < K - 1)
    z_ref = np.float32(z[0])
    if interpolation == "none":
        depth = np.where(interior, at["z0"] + z_ref, np.nan).astype(np.float32, copy=False)
        return depth, np.zeros(index.shape), interior
    if s > 1:
        wide = slice_table(wide_t.view(np.uint8), index).view(bool)
        f_lo = np.where(wide, around[-s], around[-1])
        f_hi = np.where(wide, around[s], around[1])
    else:
        f_lo, f_hi = around[-1], around[1]
    f0 = best
    if interpolation == "gaussian":
        f0 = frame_log(np.maximum(f0, _TINY))
        f_lo = frame_log(np.maximum(f_lo, _TINY))
        f_hi = frame_log(np.maximum(f_hi, _TINY))
    off, ok = peak_offset(at["u_lo"], at["u_hi"], f_lo - f0, f_hi - f0)
    ok &= interior
    # Fractional slice offset of the peak, towards the +1 or -1 neighbour, for the intensity blend.
    with np.errstate(divide="ignore", invalid="ignore"):
        if np.ndim(at["step_hi"]) == 0 and at["step_hi"] == at["step_lo"]:
            frac = off / at["step_hi"]
        else:
            frac = np.where(off * at["step_hi"] >= 0, off / at["step_hi"], off / at["step_lo"])
    frac = np.clip(np.nan_to_num(frac, copy=False), -1.0, 1.0, out=frac)
    depth = np.where(ok, at["z0"] + off + z_ref, np.nan).astype(np.float32, copy=False)
    return depth, frac, ok


class _PeakTracker:
    """Running winner-take-all of a per-pixel score over slices, keeping what the sub-step fit needs.

    Stores the best score and its slice index, the scores of the slices at +-1 and +-``step`` around it, and
    optionally the image intensities at the best slice and at +-1 (for the all-in-focus image), the running
    sum, and (``runner_up``) the best score more than ``SEPARATION`` slices from the winner (a second peak).
    Memory: about ``4 + 2 * step`` float32 frames plus 4 frames of the image dtype, independent of the number of
    slices. Updates are masked ``cv2`` copies: a frame costs a handful of passes over memory.

    The runner-up is kept in one pass: a slice far from the current winner competes with its score, and when a
    new winner comes far from the old one, the old winner competes (``min(score, best)`` is whichever of the
    two is not the winner). Scores within ``SEPARATION`` of an old winner that a new, nearby winner leaves more
    than ``SEPARATION`` away are not revisited; they lie on the flank of the same peak.
    """

    SEPARATION = 2

    def __init__(self, shape: tuple[int, int], step: int, image_dtype: np.dtype | None, keep_sum: bool,
                 runner_up: bool = False) -> None:
        self.step = step
        self.best = np.full(shape, -np.inf, np.float32)
        self.index = np.zeros(shape, np.uint16)
        self._k_frame = np.zeros(shape, np.uint16)
        self._won: list[np.ndarray] = []  # masks (0/255) of the pixels each of the last ``step`` slices won
        # around[d] holds the score at slice index + d, for d in -step..-1, 1..step
        self.around = {d: np.zeros(shape, np.float32) for d in range(-step, step + 1) if d}
        self.history = [np.zeros(shape, np.float32) for _ in range(step)]  # scores of slices k-1 .. k-step
        keep = image_dtype is not None
        self.images = {d: np.zeros(shape, image_dtype) for d in (-1, 0, 1)} if keep else None
        self.prev_image = np.zeros(shape, image_dtype) if keep else None
        self.total = np.zeros(shape, np.float32) if keep_sum else None
        self.second = np.zeros(shape, np.float32) if runner_up else None
        self.count = 0

    def add(self, score: np.ndarray, image: np.ndarray | None) -> None:
        """Fold in the score (float32, owned by the tracker from now on) and image of the next slice."""
        k = self.count
        # Slices after the current best: fill the "+d" neighbours of pixels whose best is d slices back. Those
        # are the pixels that slice k - d won and no later slice did (index == k - d), read off the masks of
        # the last folds instead of comparing the index frame again.
        for d in range(1, self.step + 1):
            if k - d >= 0:
                won = self._won[-d]
                behind = won if d == 1 else cv2.bitwise_and(won, cv2.bitwise_not(self._won[-1]))
                cv2.copyTo(score, behind, self.around[d])
                if d == 1 and self.images is not None:
                    cv2.copyTo(image, behind, self.images[1])
        if self.second is not None:
            far = cv2.compare(cv2.absdiff(self.index, k), self.SEPARATION, cv2.CMP_GT)
            cv2.copyTo(cv2.max(self.second, cv2.min(score, self.best)), far, self.second)
        new = cv2.compare(score, self.best, cv2.CMP_GT)
        self._won = self._won[1 - self.step:] + [new] if self.step > 1 else [new]
        cv2.max(self.best, score, dst=self.best)
        self._k_frame.fill(k)
        cv2.copyTo(self._k_frame, new, self.index)
        for d in range(1, self.step + 1):
            cv2.copyTo(self.history[d - 1], new, self.around[-d])
        if self.images is not None:
            cv2.copyTo(image, new, self.images[0])
            cv2.copyTo(self.prev_image, new, self.images[-1])
            np.copyto(self.prev_image, image)
        if self.total is not None:
            cv2.add(self.total, score, dst=self.total)
        self.history = [score] + self.history[:-1]
        self.count += 1

    def locate(self, z: np.ndarray, interpolation: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sub-step peak of every pixel, see :func:`locate_peak`."""
        return locate_peak(self.index, self.best, self.around, z, interpolation)

    def blend(self, frac: np.ndarray) -> np.ndarray:
        """Intensity at the fractional slice position ``index + frac`` (linear between neighbouring slices)."""
        w = np.abs(frac).astype(np.float32, copy=False)
        side = np.where(frac >= 0, self.images[1], self.images[-1])
        edge = (self.index <= 0) | (self.index >= self.count - 1)
        w[edge] = 0.0  # no neighbour on that side of the sweep
        return (1.0 - w) * self.images[0] + w * side.astype(np.float32, copy=False)


@dataclass
class FocusResult:
    """Result of :func:`shape_from_focus`.

    Attributes
    ----------
    depth_um
        (H, W) float32 height in µm (the stage coordinate at which the point is in focus), NaN where invalid.
    confidence
        (H, W) float32 in [0, 1]: the peakedness ``1 - mean(F) / max(F)`` of the point's focus curve F, or its
        average over ``confidence_window`` if that is smaller. Near 1 for a sharp, isolated peak; about 0.3 for
        the flat, noise-only curve of a textureless point.
    all_in_focus
        (H, W) float32 intensity at the interpolated peak, in the stack's intensity units.
    index
        (H, W) uint16 winner-take-all slice index (in the order the slices were given).
    depth_raw_um
        (H, W) float32 interpolated height before refinement, NaN where the peak could not be located.
    outliers
        (H, W) bool, points removed by the outlier test (valid peak, but off the local surface).
    options
        The options used, including defaults, so the result documents itself; ``max_uncertainty_um`` is the
        limit applied (µm) and ``scale_counts`` counts the points per ``scale`` (``fine``, ``coarse``,
        ``half``, ``half_coarse``, ``invalid``).
    aggregation
        With ``aggregation='afva'``: the AFVA run's training and inference times (s), device, training crop and
        tile count and final loss (see :class:`processing.afva.AfvaResult`); empty for box aggregation.
    uncertainty_um
        (H, W) float32 1-sigma height uncertainty in µm of the valid points, NaN elsewhere
        (:func:`processing.uncertainty.peak_uncertainty` and :func:`processing.uncertainty.refined_uncertainty`;
        with AFVA aggregation it is the box focus curve's).
    scale
        (H, W) uint8, how each point was measured: 0 from its own focus window, 1 on the coarse grid (its
        window too weak, its 17 px neighbourhood not), 2 and 3 by the same pipeline on the slices reduced 2 x 2
        (its 10 px window and its 34 px coarse cells, where the first two could not), 255 invalid.
    rejection
        (H, W) uint8, why a point has no height: 0 where it has one, else the code of the first decision that
        rejected it (``REJECTION_CODES``; :func:`rejection_counts` counts them by name).
    """

    depth_um: np.ndarray
    confidence: np.ndarray
    all_in_focus: np.ndarray
    index: np.ndarray
    depth_raw_um: np.ndarray
    outliers: np.ndarray
    options: dict[str, Any] = field(default_factory=dict)
    aggregation: dict[str, Any] = field(default_factory=dict)
    uncertainty_um: np.ndarray | None = None
    scale: np.ndarray | None = None
    rejection: np.ndarray | None = None

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool, True where ``depth_um`` is a measured value."""
        return np.isfinite(self.depth_um)


DEFAULTS: dict[str, Any] = dict(
    measure="tenengrad", window=5, interpolation="gaussian", interp_step=1,
    confidence_window=15, min_confidence=0.0, max_uncertainty_um=None, refine=True, guided_radius=8,
    guided_eps=0.05, guided_subsample=4,
    outlier_steps=1.0, discontinuity_steps=2.5, aggregation="box", afva_epochs=0, afva_seed=0, afva_device="auto",
)
"""The options of :func:`shape_from_focus` and :class:`FocusAccumulator` with their defaults: the one source the
job specs' unset options fall back to and their descriptions quote (api_schemas.jobs)."""


def _check_options(options: dict[str, Any]) -> dict[str, Any]:
    unknown = set(options) - set(DEFAULTS)
    if unknown:
        raise ValueError(f"unknown option(s) {sorted(unknown)}; known: {sorted(DEFAULTS)}")
    opts = {**DEFAULTS, **options}
    if opts["measure"] not in MEASURES:
        raise ValueError(f"measure must be one of {MEASURES}, got {opts['measure']!r}")
    check_window(opts["window"])
    if opts["measure"] in ("glv", "tenv") and opts["window"] < 3:
        raise ValueError(f"measure {opts['measure']!r} needs window >= 3, got {opts['window']}")
    if opts["interpolation"] not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {opts['interpolation']!r}")
    if opts["interp_step"] not in (1, 2):
        raise ValueError(f"interp_step must be 1 or 2, got {opts['interp_step']!r}")
    if not 0.0 <= float(opts["min_confidence"]) < 1.0:
        raise ValueError(f"min_confidence must be in [0, 1), got {opts['min_confidence']!r}")
    r = opts["guided_radius"]
    if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or r < 1:
        raise ValueError(f"guided_radius must be a positive integer, got {r!r}")
    g = opts["guided_subsample"]
    if isinstance(g, bool) or not isinstance(g, (int, np.integer)) or g < 1:
        raise ValueError(f"guided_subsample must be a positive integer, got {g!r}")
    if not float(opts["guided_eps"]) > 0:
        raise ValueError(f"guided_eps must be positive, got {opts['guided_eps']!r}")
    check_window(opts["confidence_window"], "confidence_window")
    if opts["aggregation"] not in AGGREGATIONS:
        raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {opts['aggregation']!r}")
    e = opts["afva_epochs"]
    if isinstance(e, bool) or not isinstance(e, (int, np.integer)) or e < 0:
        raise ValueError(f"afva_epochs must be an integer >= 0, got {e!r}")
    if isinstance(opts["afva_seed"], bool) or not isinstance(opts["afva_seed"], (int, np.integer)):
        raise ValueError(f"afva_seed must be an integer, got {opts['afva_seed']!r}")
    if opts["aggregation"] == "afva":
        from processing.afva import resolve_device  # torch is imported only when AFVA is asked for

        resolve_device(opts["afva_device"])
    m = opts["max_uncertainty_um"]
    if m is not None and (isinstance(m, bool) or not isinstance(m, (int, float, np.integer, np.floating))
                          or not m > 0):
        raise ValueError(f"max_uncertainty_um must be a positive number of µm or None, got {m!r}")
    for name in ("outlier_steps", "discontinuity_steps"):
        if opts[name] is not None and not float(opts[name]) > 0:
            raise ValueError(f"{name} must be positive or None, got {opts[name]!r}")
    return opts


class FocusAccumulator:
    """Shape from focus one slice at a time, so processing runs while the stage moves.

    Parameters
    ----------
    **options
        The options of :func:`shape_from_focus`. ``edges=True`` additionally tracks the per-pixel peak of the
        Sobel focus measure averaged over ``edge_window`` pixels, and the running mean image, so that
        :func:`processing.eff.edge_from_focus` can be called on the accumulator: one Z-sweep, dense and edge
        results.

    Examples
    --------
    >>> acc = FocusAccumulator(window=9)
    >>> for image, z in zip(stack, z_um):   # doctest: +SKIP
    ...     acc.add(image, z)
    >>> result = acc.result()               # doctest: +SKIP
    """

    _scales = True  # with the half-resolution scales

    def __init__(self, *, edges: bool = False, edge_window: int = 3, **options: Any) -> None:
        self.options = _check_options(options)
        self.edges = bool(edges)
        self.edge_window = check_window(edge_window, "edge_window")
        self._z: list[float] = []
        self._shape: tuple[int, int] | None = None
        self._dtype: np.dtype | None = None
        self._dense: _PeakTracker | None = None
        self._edge: _PeakTracker | None = None
        self._image_sum: np.ndarray | None = None
        self._coarse: _PeakTracker | None = None
        self._noise = SensorNoise()
        # AFVA's network takes the whole stack, so with it the accumulator keeps every slice.
        self._slices: list[np.ndarray] | None = [] if self.options["aggregation"] == "afva" else None
        # the half-resolution scales (box aggregation: they measure what the finer scales could not, whatever
        # aggregated those), fed by add only; an infinite limit keeps every located peak, so no point waits for them
        limit = self.options["max_uncertainty_um"]
        self._half = (_HalfScale(dict(self.options, aggregation="box"))
                      if self._scales and (limit is None or np.isfinite(limit)) else None)

    @property
    def z_um(self) -> np.ndarray:
        """Heights of the slices added so far."""
        return np.asarray(self._z, np.float64)

    @property
    def count(self) -> int:
        return len(self._z)

    def add(self, image: np.ndarray, z_um: float) -> None:
        """Add one slice taken at stage height ``z_um``.

        Raises
        ------
        ValueError
            If the image is not 2-D of a supported dtype, its shape or dtype differs from the first slice's, or
            ``z_um`` is not finite, repeats an earlier height or breaks the monotonic order of the sweep.
        """
        check_image(image)
        self._check_slice(image, z_um)
        self._fold(image, float(z_um), self._measure(image))

    def _check_slice(self, image: np.ndarray, z_um: float) -> None:
        z = float(z_um)
        if not np.isfinite(z):
            raise ValueError(f"z_um must be finite, got {z_um!r}")
        if self._shape is not None and (image.shape != self._shape or image.dtype != self._dtype):
            raise ValueError(f"slice {len(self._z)} is {image.shape} {image.dtype}, the sweep started with "
                             f"{self._shape} {self._dtype}")
        if len(self._z) >= MAX_SLICES:
            raise ValueError(f"a sweep holds at most {MAX_SLICES} slices (the slice index is uint16)")
        if self._z:
            if z in self._z:
                raise ValueError(f"z_um {z} µm repeats the height of slice {self._z.index(z)}")
            if len(self._z) >= 2 and (z - self._z[-1]) * (self._z[1] - self._z[0]) < 0:
                raise ValueError(f"z_um {z} µm breaks the monotonic order of the sweep (previous {self._z[-1]})")

    def add_scored(self, image: np.ndarray, z_um: float, score: np.ndarray) -> None:
        """Add one slice whose focus the caller measured with another cue (e.g. the agreement of a light field's
        views): ``score`` (H, W) float32, larger is better, takes the place of the focus measure; the rest of the
        pipeline (winner-take-all, interpolation, all-in-focus image, confidence, refinement) is the same.

        Raises
        ------
        ValueError
            As :meth:`add`; also for a score of another shape than the image, not float32 or not finite, and for
            an accumulator with ``edges=True`` (edge from focus needs its own Sobel measure).
        """
        check_image(image)
        self._check_slice(image, z_um)
        if self.edges:
            raise ValueError("add_scored needs an accumulator without edges=True")
        if not isinstance(score, np.ndarray) or score.shape != image.shape or score.dtype != np.float32:
            raise ValueError(f"score must be a float32 array of the image's shape {image.shape}, got "
                             f"{getattr(score, 'dtype', type(score).__name__)} {getattr(score, 'shape', '')}")
        if not np.isfinite(score).all():
            raise ValueError("score must be finite")
        self._fold(image, float(z_um), (score, None, coarse_focus(score, COARSE_FACTOR)), half=False)

    def _measure(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Focus of one slice for the dense tracker, with ``edges`` the raw Sobel energy, and the dense focus on
        the coarse grid (thread-safe)."""
        dense = focus_measure(image, self.options["measure"], self.options["window"])
        edge = focus_measure(image, "tenengrad", self.edge_window) if self.edges else None
        return dense, edge, coarse_focus(dense, COARSE_FACTOR)

    def _fold(self, image: np.ndarray, z: float, scores: tuple[np.ndarray, np.ndarray | None],
              half: bool = True) -> None:
        if self._shape is None:
            self._shape, self._dtype = image.shape, image.dtype
            self._dense = _PeakTracker(image.shape, self.options["interp_step"], image.dtype, keep_sum=True)
            # the runner-up only on the coarse grid (1/16 of the work): a full-resolution point takes its coarse
            # cell's wrong-peak bound when that is larger
            self._coarse = _PeakTracker(scores[2].shape, 1, None, keep_sum=True, runner_up=True)
            if self.edges:
                self._edge = _PeakTracker(image.shape, 1, None, keep_sum=True, runner_up=True)
                self._image_sum = np.zeros(image.shape, np.float64)  # exact for integer images
        self._dense.add(scores[0], image)
        self._coarse.add(scores[2], None)
        if half and self._half is not None and min(image.shape) >= HALF_FACTOR * _MIN_HALF_PX:
            # here rather than in _measure: feed measures the next slice on the other core meanwhile, and that
            # full-resolution measure is the longer of the two halves of a slice's work
            small = cv2.resize(image, (image.shape[1] // HALF_FACTOR, image.shape[0] // HALF_FACTOR),
                               interpolation=cv2.INTER_AREA)
            self._half._fold(small, z, self._half._measure(small))
        self._noise.add(image)
        if self.edges:
            self._edge.add(scores[1], None)
            cv2.accumulate(image, self._image_sum)
        if self._slices is not None:
            self._slices.append(np.array(image, copy=True))
        self._z.append(z)

    def _checked_z(self) -> np.ndarray:
        if self._shape is None:
            raise ValueError("no slices added yet")
        return check_z(self._z)

    def result(self, progress: Callable[[float, float], None] | None = None) -> FocusResult:
        """Finish the sweep: interpolate, build the all-in-focus image, refine. The accumulator stays usable.

        ``progress(fraction, eta_s)`` is called during AFVA training (see
        :func:`processing.afva.aggregate_focus_volume`); box aggregation does not call it.
        """
        z = self._checked_z()
        opts = self.options
        box = self._dense
        dz_um = float(np.median(np.abs(np.diff(z))))
        with np.errstate(divide="ignore", invalid="ignore"):
            peakness = np.where(box.best > 0, 1.0 - (box.total / np.float32(box.count)) / box.best, 0.0)
        # On a textureless patch the per-pixel ratio fluctuates with the noise and a few pixels always look
        # peaked, but their neighbourhood average stays low; next to texture the average is high while the
        # pixel's own curve, lit only by defocused spill, is flat. The smaller of the two catches both.
        peakness = peakness.astype(np.float32, copy=False)
        conf = np.clip(np.minimum(peakness, box_mean(peakness, opts["confidence_window"])), 0.0, 1.0)
        tr, info = (box, {}) if opts["aggregation"] == "box" else self._afva_tracker(progress)
        depth_raw, frac, ok = tr.locate(z, opts["interpolation"])
        aif = tr.blend(frac)
        noise_var = self._noise.variance(box_mean(box.images[0].astype(np.float32, copy=False), opts["window"]))
        coarse_depth, coarse_ok = self._coarse.locate(z, opts["interpolation"])[::2]
        small, shape = coarse_depth.shape[::-1], depth_raw.shape[::-1]
        coarse = self._peak(self._coarse, z, cv2.resize(noise_var, small, interpolation=cv2.INTER_AREA),
                            COARSE_FACTOR)
        # A peak that the point's neighbourhood does not show on the coarse grid is no better than its chance
        # of being noise there: a few pure-noise points always peak clearly at full resolution.
        fine = self._peak(box, z, noise_var, 1,
                          other_wrong=cv2.resize(coarse["wrong_peak"], shape, interpolation=cv2.INTER_NEAREST))
        # a linear blend of the coarse depth is only a measurement where the coarse points it mixes all are
        blend_ok = cv2.erode(coarse_ok.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
        coarse_sigma = cv2.resize(np.where(blend_ok, coarse["sigma_um"], np.inf).astype(np.float32, copy=False), shape,
                                  interpolation=cv2.INTER_NEAREST)
        coarse_spread = cv2.resize(window_stds(coarse_depth, coarse_ok, (3,))[0], shape,
                                   interpolation=cv2.INTER_NEAREST)
        coarse_depth = cv2.resize(np.where(coarse_ok, coarse_depth, 0).astype(np.float32, copy=False), shape,
                                  interpolation=cv2.INTER_LINEAR)
        range_um = float(abs(z[-1] - z[0]))
        wrong, fit_um, second = fine["wrong_peak"], fine["fit_um"], coarse["wrong_second"]
        limit = opts["max_uncertainty_um"]
        limit = DEFAULT_MAX_UNCERTAINTY_STEPS * dz_um if limit is None else float(limit)
        fine = np.where(ok, fine["sigma_um"], np.inf)
        use_fine = ok & (fine <= limit)
        use_coarse = ~use_fine & np.isfinite(coarse_sigma) & (coarse_sigma <= limit) & (coarse_sigma < fine)
        valid = (use_fine | use_coarse) & (conf >= opts["min_confidence"])
        raw = np.where(use_coarse, coarse_depth, depth_raw)
        sigma = np.where(use_coarse, coarse_sigma, fine).astype(np.float32, copy=False)
        scale = np.where(valid, use_coarse.view(np.uint8), np.uint8(255))  # 0 fine, 1 coarse, 255 invalid
        rejection = _unmeasured_reasons(valid, use_fine | use_coarse, tr.index, tr.count, ok, fit_um, wrong,
                                        second, shape, range_um)
        outliers = np.zeros(valid.shape, bool)
        if opts["refine"] and valid.any():
            fallback = slice_table(z.astype(np.float32), tr.index)
            depth, outliers, jump = _refine(np.where(ok | use_coarse, raw, fallback), conf, valid, aif,
                                            self._dtype, dz_um, opts, use_coarse)
            kept = np.isfinite(depth)
            sigma = refined_uncertainty(sigma, raw, depth, kept, use_coarse, opts["window"],
                                        3 * COARSE_FACTOR + opts["window"], coarse_spread)
            # in the order of the refinement's decisions; a point the guided filter could not reach has no
            # measured neighbour within its radius, and one with an infinite uncertainty too few in its box
            dropped = valid & ~kept
            rejection[dropped] = REJECTION["unconfirmed"]
            rejection[dropped & jump] = REJECTION["discontinuity"]
            rejection[outliers] = REJECTION["outlier"]
            uncertain = kept & ~(sigma <= limit)
            rejection[uncertain] = np.where(np.isinf(sigma[uncertain]), np.uint8(REJECTION["unconfirmed"]),
                                            np.uint8(REJECTION["inconsistent"]))
            depth[uncertain] = np.nan
        else:
            depth = np.where(valid, raw, np.nan).astype(np.float32, copy=False)
        final = np.isfinite(depth)
        scale[~final] = 255
        if self._half is not None and self._half.count == self.count:
            self._fill_from_half(depth, sigma, scale, rejection)
            final = np.isfinite(depth)
        used = dict(opts, max_uncertainty_um=limit,
                    scale_counts={name: int(np.count_nonzero(scale == code)) for name, code in
                                  (("fine", 0), ("coarse", 1), ("half", 2), ("half_coarse", 3), ("invalid", 255))})
        return FocusResult(depth_um=depth, confidence=conf, all_in_focus=aif.astype(np.float32, copy=False),
                           index=tr.index.copy(), depth_raw_um=depth_raw, outliers=outliers, options=used,
                           aggregation=info, uncertainty_um=np.where(final, sigma, np.float32(np.nan)),
                           scale=scale, rejection=rejection)

    def _fill_from_half(self, depth: np.ndarray, sigma: np.ndarray, scale: np.ndarray, rejection: np.ndarray) -> None:
        """Give the points that the finer scales found too weak to measure (``_HALF_FILLS``; not those out of range,
        off the surface, at a jump or inconsistent with their neighbours) the half-resolution pipeline's height and
        uncertainty, where it measured them and their eight neighbours: linear between its points; points of its
        coarse grid only within ``HALF_COARSE_LIMIT`` of the limit. In place."""
        weak = np.isin(rejection, _HALF_FILLS)
        if not weak.any():
            return
        half = self._half.result()
        ok = cv2.erode(half.valid.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
        # its coarse grid (scale 1 there) only within the stricter limit (see HALF_COARSE_LIMIT)
        ok &= (half.scale != 1) | (half.uncertainty_um <= HALF_COARSE_LIMIT * half.options["max_uncertainty_um"])
        shape = depth.shape[::-1]
        up_sigma = cv2.resize(np.where(ok, half.uncertainty_um, np.inf).astype(np.float32, copy=False), shape,
                              interpolation=cv2.INTER_NEAREST)
        fill = weak & np.isfinite(up_sigma)
        # every half-resolution point that a filled point's interpolation reaches is valid (ok is eroded)
        up = cv2.resize(np.where(half.valid, half.depth_um, 0).astype(np.float32, copy=False), shape,
                        interpolation=cv2.INTER_LINEAR)
        depth[fill] = up[fill]
        sigma[fill] = up_sigma[fill]
        scale[fill] = cv2.resize(half.scale, shape, interpolation=cv2.INTER_NEAREST)[fill] + np.uint8(2)
        rejection[fill] = REJECTION["valid"]

    def _peak(self, tr: _PeakTracker, z: np.ndarray, noise_var: np.ndarray, factor: int,
              other_wrong: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Uncertainty of the tracker's peaks, :func:`processing.uncertainty.peak_uncertainty` with the +-1
        neighbours."""
        return peak_uncertainty(tr.best, tr.around[-1], tr.around[1], tr.total, tr.count, noise_var, second=tr.second,
                                other_wrong=other_wrong,
                                measure=self.options["measure"], window=self.options["window"], factor=factor,
                                intensity_scale=intensity_scale(self._dtype),
                                spacing_um=float(np.median(np.abs(np.diff(z)))), range_um=float(abs(z[-1] - z[0])),
                                gaussian=self.options["interpolation"] == "gaussian")

    def _afva_tracker(self, progress) -> tuple[_PeakTracker, dict[str, Any]]:
        """Peak tracker over the AFVA volume: the prior run on the kept slices (adapted first, with the box
        winner-take-all as its coarse depth X0, seed 001 Sect. 2.1, when ``afva_epochs`` > 0). The confidence
        stays the box focus curve's: it says whether the point has texture to measure, which aggregation cannot
        create."""
        from processing.afva import aggregate_focus_volume

        opts = self.options
        stack = np.stack(self._slices)
        res = aggregate_focus_volume(stack, self._dense.index, epochs=opts["afva_epochs"], seed=opts["afva_seed"],
                                     device=opts["afva_device"], progress=progress)
        tr = _PeakTracker(self._shape, opts["interp_step"], self._dtype, keep_sum=False)
        for k in range(stack.shape[0]):
            tr.add(res.volume[k], stack[k])
        info = dict(method="afva", train_s=res.train_s, infer_s=res.infer_s, device=res.device,
                    crop_px=list(res.crop_px), tiles=res.tiles, final_loss=res.losses[-1] if res.losses else None,
                    **res.options)
        return tr, info


class _HalfScale(FocusAccumulator):
    """The dense pipeline on slices reduced ``HALF_FACTOR`` times, nested in a :class:`FocusAccumulator` (which
    feeds it the reduced slices and their focus); it has no half scale of its own."""

    _scales = False

    def __init__(self, options: dict[str, Any]) -> None:
        super().__init__(**options)


# the rejections a coarser scale may overturn: too little evidence at the finer ones
_HALF_FILLS = np.array([REJECTION[name] for name in ("no_contrast", "multimodal", "unconfirmed")],
                       np.uint8)


def _refine(raw: np.ndarray, conf: np.ndarray, valid: np.ndarray, aif: np.ndarray, dtype: np.dtype, dz_um: float,
            opts: dict[str, Any], coarse: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Outlier and discontinuity removal, then the confidence-weighted guided filter ([3]_ Sect. III-D).

    1. Outliers: points more than ``outlier_steps`` Z steps from the 5x5 median of the depth map around them,
       i.e. isolated convex or concave points that break the continuous-surface assumption. Invalid points
       enter the median as the confidence-weighted mean of their valid neighbours, so holes do not breed
       outliers.
    2. Discontinuities: where the median-filtered depth jumps by more than ``discontinuity_steps`` Z steps within
       3x3 pixels, the aggregation window saw two heights and its winner may belong to either; points within half
       a window of such a jump are dropped (for points measured on the ``coarse`` grid, half the coarse window).
    3. The guided filter ([4]_), weighted by the confidence, smooths the remaining points; dropped points weigh
       nothing, so they neither pull their neighbours nor cross a step. Its guide has three channels: the
       all-in-focus image (the seeds' guide, regularised by ``guided_eps``) and the pixel coordinates x and y
       (regularised by ``_PLANE_EPS_PX2``), so each window's model is a plane plus an intensity term: sloped
       surfaces are kept sloped, also at the image border, where a grey-guided (or box) filter drags them
       towards the window mean. Windows are weighed by how well their model fits, so that ridges and valleys
       are not rounded off (see ``residual_floor`` of :func:`processing.guided.guided_filter`).

    Returns the refined depth (NaN where invalid), the outlier mask and the mask of the points next to a jump.
    """
    weights = conf * valid
    with np.errstate(divide="ignore", invalid="ignore"):  # the fill's window is the median's
        fill = box_mean(np.where(valid, raw, 0.0).astype(np.float32, copy=False) * weights, 5) / box_mean(weights, 5)
    filled = np.where(valid | ~np.isfinite(fill), raw, fill).astype(np.float32, copy=False)
    med = cv2.medianBlur(filled, 5)
    outliers = np.zeros(valid.shape, bool)
    if opts["outlier_steps"] is not None:
        outliers = valid & ~(np.abs(raw - med) <= opts["outlier_steps"] * dz_um)
    keep = valid & ~outliers
    near_jump = np.zeros(valid.shape, bool)
    if opts["discontinuity_steps"] is not None:
        square3 = np.ones((3, 3), np.uint8)
        jump = (cv2.dilate(med, square3) - cv2.erode(med, square3)) > opts["discontinuity_steps"] * dz_um
        # only jumps between heights that measured points support: where no valid point is within the fill's
        # window, the median sees the unreliable raw peaks, whose scatter is no jump of the surface
        supported = (valid | np.isfinite(fill)).view(np.uint8)
        jump &= cv2.erode(cv2.medianBlur(supported * np.uint8(255), 5), square3).view(bool)
        half = opts["window"] // 2
        near_jump = cv2.dilate(jump.view(np.uint8), np.ones((2 * half + 1,) * 2, np.uint8)).view(bool) if half else jump
        if coarse is not None:  # a coarse window is 17 px wide
            half = (3 * COARSE_FACTOR + opts["window"]) // 2
            near_jump = near_jump | (coarse & cv2.dilate(jump.view(np.uint8),
                                                         np.ones((2 * half + 1,) * 2, np.uint8)).view(bool))
        keep &= ~near_jump
    yy, xx = np.indices(raw.shape, dtype=np.float32)
    guide = [_normalised_guide(aif, dtype), xx, yy]
    eps = [opts["guided_eps"], _PLANE_EPS_PX2, _PLANE_EPS_PX2]
    smooth = guided_filter(guide, raw, opts["guided_radius"], eps, conf * keep,
                           residual_floor=(_RESIDUAL_FLOOR_STEPS * dz_um) ** 2, subsample=opts["guided_subsample"])
    return np.where(keep, smooth, np.nan).astype(np.float32, copy=False), outliers, near_jump


def _unmeasured_reasons(valid: np.ndarray, usable: np.ndarray, index: np.ndarray, count: int, ok: np.ndarray,
                        fit_um: np.ndarray, wrong: np.ndarray, second: np.ndarray, size_wh: tuple[int, int],
                        range_um: float) -> np.ndarray:
    """The rejection map before refinement (``REJECTION_CODES``): 0 where ``valid``; a peak at the sweep's ends
    that stands out of the curve's floor; an uncertainty over the limit (``usable`` False: neither the point nor
    its coarse cell within it) by its larger part: the three-point fit's noise ``fit_um`` (no contrast) or the
    wrong-peak bound ``wrong``, which is multimodal where at least half of it is the coarse cell's second-mode
    probability ``second`` (coarse grid, upsampled to ``size_wh``); a flat curve (no vertex, ``ok`` False) has no
    contrast; a usable point that is not ``valid`` is below ``min_confidence``."""
    rejection = np.zeros(valid.shape, np.uint8)
    bad = ~valid
    if not bad.any():
        return rejection
    rejection[bad] = REJECTION["low_confidence"]
    weak = ~usable
    modes = cv2.resize(second, size_wh, interpolation=cv2.INTER_NEAREST)[weak]
    chance = wrong[weak]
    # the variance each part adds, as in the uncertainty: the fit's (capped at the sweep) and a wrong peak's
    multimodal = ((chance * range_um**2 / 12.0 > np.minimum(fit_um[weak], range_um) ** 2)
                  & (modes >= 0.5 * chance) & ok[weak])
    rejection[weak] = np.where(multimodal, np.uint8(REJECTION["multimodal"]), np.uint8(REJECTION["no_contrast"]))
    # a peak at an end of the sweep is a surface outside it where the peak stands out of the curve's floor (a
    # wrong-peak bound under one half); a flat, noise-only curve peaks at an end by chance, for want of contrast
    rejection[weak & ((index == 0) | (index >= count - 1)) & (wrong < 0.5)] = REJECTION["out_of_range"]
    return rejection


def _normalised_guide(aif: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """All-in-focus image in [0, 1] so that ``guided_eps`` means the same for every bit depth."""
    if dtype == np.uint8:
        return aif * np.float32(1.0 / 255.0)
    if dtype == np.uint16:
        return aif * np.float32(1.0 / 65535.0)
    lo, hi = float(np.min(aif)), float(np.max(aif))
    return (aif - lo) / np.float32(hi - lo) if hi > lo else np.zeros_like(aif)


def shape_from_focus(stack: np.ndarray, z_um: Any, *, progress: Callable[[float, float], None] | None = None,
                     **options: Any) -> FocusResult:
    """Dense height map from a focus stack.

    Parameters
    ----------
    stack : (K, H, W) ndarray of uint8, uint16, float32 or float64
        Images taken at the stage heights ``z_um``.
    z_um : (K,) array_like of float
        Stage heights in µm, strictly monotonic (increasing or decreasing), not necessarily uniform.
    measure : {'tenengrad', 'mlap', 'sml', 'glv', 'tenv'}, default 'tenengrad'
        Focus measure, see :func:`processing.focus.focus_measure`.
    window : int, default 5
        Odd side of the box aggregation window in pixels. Larger windows average more noise away but mix the
        heights of the window's points: on steep flanks and at ridges the refinement recovers more from a small
        window than a large one can keep.
    interpolation : {'gaussian', 'quadratic', 'none'}, default 'gaussian'
        Sub-step peak model: a parabola through the log (Gaussian, [2]_) or the value (quadratic) of the focus
        at the winning slice and two neighbours; 'none' keeps the winning slice's height.
    interp_step : {1, 2}, default 1
        Neighbours at +-1 or +-2 slices for the three-point fit (+-2 as in Pertuz's toolbox [1]_, falling back
        to +-1 next to the ends of the sweep).
    confidence_window : int, default 15
        Odd side of the neighbourhood over which the peakedness is averaged for the confidence.
    min_confidence : float in [0, 1), default 0
        Points whose confidence (see :class:`FocusResult`) is below are invalid (NaN). Off by default since
        validity comes from the uncertainty (``max_uncertainty_um``); the former default was 0.45.
    max_uncertainty_um : float or None, default None
        Points whose 1-sigma height uncertainty (``FocusResult.uncertainty_um``, see
        :mod:`processing.uncertainty`) exceeds this are invalid. None: 0.75 of the median Z step (the value used
        is in ``options``); ``float('inf')`` keeps every located peak.
    refine : bool, default True
        Outlier and discontinuity removal and the guided filter. ``refine=False`` with ``window=9``,
        ``min_confidence=0`` and ``max_uncertainty_um=float('inf')`` is the plain textbook pipeline.
    guided_radius : int, default 8
        Guided filter window radius in pixels [4]_.
    guided_eps : float, default 0.05
        Guided filter regularisation of the intensity channel, in squared intensity of the all-in-focus image
        scaled to [0, 1]; small values let the depth follow intensity edges.
    outlier_steps : float or None, default 1.0
        Points further than this many (median) Z steps from the 5x5 median of the depth around them are removed
        as outliers; None keeps them.
    discontinuity_steps : float or None, default 2.5
        Where the depth jumps by more than this many Z steps within 3x3 pixels, points within half a focus
        window of the jump are removed; None keeps them.
    aggregation : {'box', 'afva'}, default 'box'
        How the focus volume is aggregated before the winner-take-all: the ``window`` box, or the adaptive focus
        volume aggregation network (seed 001) as a prior trained on simulated sweeps, optionally adapted to this
        stack with the box winner-take-all as its coarse depth (:func:`processing.afva.aggregate_focus_volume`;
        interpolation, all-in-focus image, confidence and refinement are the same). AFVA keeps the whole stack
        in memory and costs seconds (see docs/afva.md).
    afva_epochs : int, default 0
        AFVA adaptation epochs on this stack; 0 runs the prior as trained.
    afva_seed : int, default 0
        Seed of the AFVA adaptation's noise and crops; the same seed gives the same result on the same device.
    afva_device : str, default 'auto'
        ``'auto'`` (CUDA when present, else CPU), ``'cpu'``, ``'cuda'`` or ``'cuda:N'``.
    progress : callable, optional
        ``progress(fraction, eta_s)``, called during AFVA training (see :meth:`FocusAccumulator.result`).

    Returns
    -------
    FocusResult
        ``depth_um`` (NaN where invalid), ``uncertainty_um``, ``scale``, ``confidence``, ``all_in_focus``,
        ``index``, ``depth_raw_um``, ``outliers`` and ``options`` (with ``scale_counts``).

    Raises
    ------
    ValueError
        For a stack that is not (K, H, W) of a supported dtype, a ``z_um`` whose length differs from K, fewer than
        three slices, NaN or infinite heights, heights that repeat or are not monotonic, or an unknown or
        out-of-range option. The message names the problem.

    Notes
    -----
    Points whose focus peaks at the first or last slice are invalid: the surface may lie outside the sweep.
    """
    check_stack(stack)
    z = check_z(z_um, stack.shape[0])
    acc = FocusAccumulator(**options)
    feed(acc, stack, z)
    return acc.result(progress)


def feed(acc: FocusAccumulator, stack: np.ndarray, z: np.ndarray) -> None:
    """Add a validated stack to ``acc``, measuring slice k+1 on a second core while slice k is folded in.

    cv2 releases the GIL, so the two halves of the per-slice work run in parallel; the order of the folds, and
    so the result, is the same as adding the slices one by one.
    """
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(acc._measure, stack[0])
        for k in range(stack.shape[0]):
            scores = pending.result()
            if k + 1 < stack.shape[0]:
                pending = pool.submit(acc._measure, stack[k + 1])
            acc._fold(stack[k], float(z[k]), scores)
