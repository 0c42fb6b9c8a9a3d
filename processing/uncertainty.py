"""Per-point height uncertainty of shape and edge from focus, from the evidence each point's focus curve holds.

A point's height is the vertex of a three-point fit to its focus curve F(z) (processing.sff.locate_peak). Two
things make it wrong:

1. **Noise on the three samples** moves the vertex a little. The focus measure's noise follows from the sensor's:
   for a quadratic measure (Tenengrad, grey-level variance) ``F = mean_w(g^2)`` of a linear filter output
   ``g = s + n``, so ``var F = v + 2 (F - q) v / q``, where ``q`` and ``v`` are the mean and variance of the
   measure of pure sensor noise at the point's noise level (the cross term ``2 s n`` and the ``n^2`` term; [1]_
   eq. 9-12 in this notation). ``q`` and ``v`` per unit noise are measured once per measure and window on white
   noise (:func:`unit_noise`); the sensor's noise variance as a function of intensity (shot + read) is estimated
   from the stack itself (:class:`SensorNoise`). The vertex's standard deviation then follows by propagating the
   three samples' variances through the fit (:func:`vertex_sigma`), which weighs the peak's curvature against
   its noise.
2. **A wrong peak**: where the peak does not stand out of the curve's floor by much more than the noise, another
   slice may have won by chance; the height is then anywhere in the sweep. The probability of that is bounded by
   the chance that any of the floor's slices exceeds the peak (:func:`wrong_peak_probability`), and it adds the
   variance of a height uniform over the sweep.

The first is Pertuz et al.'s reliability idea ([2]_: the fitted peak's sharpness and its height over the
floor) made quantitative with a noise model, so it comes out in µm; ISO 25178-606 ([3]_) asks for exactly
this kind of per-point quality map for focus-variation instruments. Shape from focus adds the neighbourhood's
agreement after refinement (processing.sff).

References
----------
.. [1] S. Pertuz, D. Puig, M. A. Garcia, "Analysis of focus measure operators for shape-from-focus", Pattern
       Recognition 46 (2013) 1415-1432 (focus measures and their noise behaviour).
.. [2] S. Pertuz, D. Puig, M. A. Garcia, A. Fusiello, "Reliability measure for shape-from-focus", Image and
       Vision Computing 31 (2013) 725-734 (the fitted peak's sharpness and height over the curve's floor as a
       per-point reliability; the SFF toolbox's ``R``).
.. [3] ISO 25178-606:2015, Geometrical product specifications - Surface texture: Areal - Part 606: Nominal
       characteristics of non-contact (focus variation) instruments.
.. [4] J. Immerkær, "Fast noise variance estimation", Computer Vision and Image Understanding 64 (1996)
       300-302.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
from scipy.special import ndtr

from processing._box import box_mean
from processing.focus import focus_measure

# How the measure of pure noise scales with the noise's standard deviation: quadratic measures as its square,
# the Laplacian sums of absolute values linearly, the Tenengrad variance as the fourth power.
NOISE_POWER = {"tenengrad": 2, "glv": 2, "tenv": 4, "mlap": 1, "sml": 1}
# Immerkær's kernel, the outer product of [1, -2, 1] with itself: sum of squares 36.
_IMMERKAER_GAIN = 36.0
# Stripes of three rows sampled per slice for the noise estimate: 6k samples per slice pair at 768 px per row,
# 200k over a 35-slice sweep.
_STRIPES = 8
_BINS = 16
_MIN_BIN_SAMPLES = 200
# |r| histogram: log-spaced bins, 32 per octave (2 % wide: the quartile to 1 % in sigma), over 2^-24..1 of the
# intensity span.
_R_PER_OCTAVE = 32
_R_OFFSET = 24 * _R_PER_OCTAVE
_R_BINS = _R_OFFSET + 1


def coarse_focus(focus: np.ndarray, factor: int) -> np.ndarray:
    """A focus map on a grid ``factor`` times coarser: the area mean over ``factor`` x ``factor`` cells, then a
    3 x 3 box on the coarse grid, so each coarse value aggregates about ``3 factor + window`` pixels square
    (the multi-scale aggregation of shape from focus)."""
    h, w = focus.shape
    small = cv2.resize(focus, (max(1, w // factor), max(1, h // factor)), interpolation=cv2.INTER_AREA)
    return box_mean(small, 3)


@lru_cache(maxsize=None)
def unit_noise(measure: str, window: int, factor: int = 1) -> tuple[float, float]:
    """Mean ``q1`` and variance ``v1`` of ``focus_measure`` on white noise of unit standard deviation (with
    ``factor`` > 1: of its :func:`coarse_focus`).

    Measured once per (measure, window, factor) on a 512 x 512 float image with a fixed seed; the interior
    only, so the reflected border does not bias it. For noise of standard deviation ``sigma`` (in the
    measure's [0, 1]-scaled units) the mean is ``q1 * sigma**p`` and the variance ``v1 * sigma**(2 p)``, ``p``
    from ``NOISE_POWER``.
    """
    rng = np.random.default_rng(12345)
    noise = rng.standard_normal((512, 512)).astype(np.float32, copy=False)
    f = focus_measure(noise, measure, window)
    if factor > 1:
        f = coarse_focus(f, factor)
    m = 2 + (window + 2) // max(factor, 1)
    f = f[m:-m, m:-m].astype(np.float64)
    return float(f.mean()), float(f.var())


class SensorNoise:
    """The sensor's noise variance as a linear function of intensity, ``a + b I`` (read + shot noise),
    estimated from consecutive slices of a sweep.

    Each new slice is differenced with the previous one on ``_STRIPES`` stripes of three rows; Immerkær's
    Laplacian-of-Laplacian kernel ([4]_) on the difference removes the smooth change of defocus between the
    slices and leaves the two slices' noise: ``r`` normal with variance ``72 sigma^2``. The ``|r|`` of all
    slice pairs are pooled in a histogram per intensity bin, and the noise read from its lower quartile
    (``0.3186 sd`` for a normal variable): texture coming into focus between two slices only adds large
    values, which a low quantile ignores. Memory: three rows per stripe and the histograms; a slice costs a
    few ``bincount`` passes over its ``_STRIPES * 3`` rows.
    """

    def __init__(self) -> None:
        self._prev: np.ndarray | None = None
        self._rows: np.ndarray | None = None
        self._lo = self._span = 0.0
        self._counts = np.zeros((_BINS, _R_BINS), np.int64)

    def add(self, image: np.ndarray) -> None:
        if self._rows is None:
            h = image.shape[0]
            starts = np.linspace(0, h - 3, min(_STRIPES, max(1, h - 2))).astype(np.intp)
            self._rows = (starts[:, None] + np.arange(3)).ravel()
            if image.dtype.kind == "f":
                lo, hi = float(image.min()), float(image.max())
            else:
                lo, hi = 0.0, float(np.iinfo(image.dtype).max) + 1.0
            self._lo, self._span = lo, max(hi - lo, 1e-12) * (1.0 + 1e-6)
        rows = image[self._rows].astype(np.float32, copy=False).reshape(-1, 3, image.shape[1])
        if self._prev is not None:
            d = rows - self._prev
            dy = d[:, 0] - 2.0 * d[:, 1] + d[:, 2]
            r = np.abs(dy[:, :-2] - 2.0 * dy[:, 1:-1] + dy[:, 2:]).ravel()
            level = (0.5 * (rows[:, 1, 1:-1] + self._prev[:, 1, 1:-1])).ravel()
            ib = np.minimum(((level - self._lo) * (_BINS / self._span)).astype(np.intp), _BINS - 1)
            rb = (np.log2(np.maximum(r / self._span, 2.0**-24)) * _R_PER_OCTAVE + _R_OFFSET).astype(np.intp)
            np.maximum(ib, 0, out=ib)
            np.minimum(rb, _R_BINS - 1, out=rb)
            self._counts += np.bincount(ib * _R_BINS + rb, minlength=_BINS * _R_BINS).reshape(_BINS, _R_BINS)
        self._prev = rows

    def model(self) -> tuple[float, float]:
        """``(a, b)`` of ``variance = a + b * intensity`` (image units), least squares over the intensity bins
        with at least ``_MIN_BIN_SAMPLES`` samples, both clipped at zero; ``(0, 0)`` before two slices."""
        n = self._counts.sum(axis=1)
        have = n >= _MIN_BIN_SAMPLES
        if not have.any():
            return 0.0, 0.0
        cum = np.cumsum(self._counts[have], axis=1)
        k = np.argmax(cum >= 0.25 * n[have, None], axis=1)
        # the quartile's bin centre back in |r| units
        q = self._span * 2.0 ** ((k + 0.5 - _R_OFFSET) / _R_PER_OCTAVE)
        var = (q / 0.3186) ** 2 / (2.0 * _IMMERKAER_GAIN)
        centres = self._lo + (np.flatnonzero(have) + 0.5) * self._span / _BINS
        if var.size == 1:
            return float(var[0]), 0.0
        b, a = np.polyfit(centres, var, 1)
        if a < 0:
            a, b = 0.0, float(max(np.sum(var * centres) / np.sum(centres * centres), 0.0))
        elif b < 0:
            a, b = float(np.mean(var)), 0.0
        return float(a), float(b)

    def variance(self, intensity: np.ndarray) -> np.ndarray:
        """Noise variance (image units squared) at the given intensities, float32."""
        a, b = self.model()
        return (np.float32(a) + np.float32(b) * np.asarray(intensity, np.float32)).astype(np.float32, copy=False)


def _noise_gain(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``2 v / q``, the cross term's factor of :func:`measure_variance` (0 for a noiseless camera, q = 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(q > 0, 2.0 * v / q, 0.0).astype(np.float32, copy=False)


def measure_variance(f: np.ndarray, q: np.ndarray, v: np.ndarray, gain: np.ndarray | None = None) -> np.ndarray:
    """Variance of a focus value ``f`` whose pure-noise mean is ``q`` and variance ``v``: ``v + 2 s v / q``
    with the signal part ``s = max(f - q, 0)`` (see the module docstring). ``gain``, if given, is ``2 v / q``
    computed once for several ``f`` of the same points."""
    if gain is None:
        gain = _noise_gain(q, v)
    signal = np.maximum(f - q, 0.0)
    signal *= gain
    signal += v
    return signal


def frame_log(a: np.ndarray) -> np.ndarray:
    """Natural logarithm of positive float32 values: cv2's vectorised one for frames, numpy's for the 1-D point
    arrays of edge from focus (cv2 takes a short 1-D array for a scalar)."""
    return cv2.log(a) if a.ndim == 2 else np.log(a)


def vertex_sigma(f_lo: np.ndarray, f0: np.ndarray, f_hi: np.ndarray, var_lo: np.ndarray, var0: np.ndarray,
                 var_hi: np.ndarray, spacing_um, gaussian: bool) -> np.ndarray:
    """Standard deviation (µm) of the three-point vertex from the samples' variances, to first order.

    With ``L`` the samples (their logarithms for the Gaussian fit, whose variance is then ``var / f^2``) and
    ``D = L- - 2 L0 + L+ < 0``, the vertex is ``h (L- - L+) / (2 D)``; its partial derivatives give the variance
    ``h^2 [var- (L+ - L0)^2 + var+ (L- - L0)^2 + var0 (L- - L+)^2] / D^4``. Infinite where ``D >= 0`` (no peak).
    float32, element-wise.
    """
    # floored so that the squares stay normal float32 numbers (a flat, noiseless curve is exactly 0)
    f_lo, f0, f_hi = (np.maximum(np.asarray(a, np.float32), np.float32(1e-18)) for a in (f_lo, f0, f_hi))
    if gaussian:
        l_lo, l0, l_hi = frame_log(f_lo), frame_log(f0), frame_log(f_hi)
        # the logarithms are taken, so the (floored, hence fresh) samples can be squared in place
        for f in (f_lo, f0, f_hi):
            f *= f
        var_lo, var0, var_hi = var_lo / f_lo, var0 / f0, var_hi / f_hi
    else:
        l_lo, l0, l_hi = f_lo, f0, f_hi
    a, b, c = l_hi - l0, l_lo - l0, l_lo - l_hi
    d = a + b
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # in place: these are whole frames at the end of every sweep
        a *= a
        a *= var_lo
        b *= b
        b *= var_hi
        c *= c
        c *= var0
        a += b
        a += c
        sigma = np.sqrt(a, out=a)
        sigma *= np.float32(abs(spacing_um))
        sigma /= d * d
    sigma[~(d < 0)] = np.inf
    return sigma


def wrong_peak_probability(f0: np.ndarray, floor: np.ndarray, var0: np.ndarray, var_floor: np.ndarray,
                           n_floor: int) -> np.ndarray:
    """Bound on the probability that the winning slice is not the true peak: that any of ``n_floor`` slices at
    the curve's floor level, with their noise, beat the peak (union bound ``n Q(z)``, clipped to 1), where
    ``z = (f0 - floor) / sqrt(var0 + var_floor)``: the peak's prominence over the floor against the noise of
    both."""
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (f0 - floor) / np.sqrt(var0 + var_floor)
    # Q(z) only where it can matter: beyond 9 sigma it is below 1e-19, whatever the number of slices; a 0 / 0
    # (a flat, noiseless curve) counts as no prominence at all
    p = np.zeros(z.shape, np.float32)
    near = ~(z >= 9.0)
    p[near] = np.minimum(1.0, max(n_floor, 1) * ndtr(-np.nan_to_num(z[near], nan=0.0)))
    return p


def peak_uncertainty(best: np.ndarray, f_lo: np.ndarray, f_hi: np.ndarray, total: np.ndarray,
                     count: int, noise_var: np.ndarray, *, second: np.ndarray | None = None,
                     other_wrong: np.ndarray | None = None, measure: str, window: int,
                     factor: int, intensity_scale: float, spacing_um: float, range_um: float,
                     gaussian: bool) -> dict[str, np.ndarray]:
    """Height uncertainty of focus-curve peaks, element-wise.

    Parameters
    ----------
    best, f_lo, f_hi
        The curve at its winning slice and at the two neighbours of the three-point fit.
    total, count
        Sum of the curve over its ``count`` slices (for the floor).
    noise_var
        The sensor's noise variance at each point, in squared image units (:class:`SensorNoise`).
    second
        The curve's runner-up, its highest value more than two slices from the peak (a second mode), if
        tracked: the chance that it is the true peak, ``Q((best - second) / sqrt(var0 + var2))``, adds to the
        wrong-peak bound (multimodality).
    other_wrong
        Another estimate of the same points' wrong-peak probability (shape from focus: their coarse cell's); the
        larger of the two is used.
    measure, window, factor
        The focus measure, its window and the coarse-grid factor (1: full resolution), for :func:`unit_noise`.
    intensity_scale
        The factor that maps image units to the measure's (1/255 for 8 bit).
    spacing_um
        Height between the fit's neighbours and the winner.
    range_um
        Height range of the sweep: a wrong peak is anywhere in it.
    gaussian
        The fit is a parabola through the logarithms (else through the values).

    Returns
    -------
    dict
        ``sigma_um`` (the 1-sigma height uncertainty), ``fit_um`` (the noise part),
        ``wrong_peak`` (the probability bound), ``floor`` (the curve's mean off the peak), ``wrong_second`` (the
        part of the bound from the runner-up, the multimodality; zeros without ``second``).
    """
    q1, v1 = unit_noise(measure, window, factor)
    p = NOISE_POWER[measure]
    # float32 throughout: these are frame-sized temporaries at the end of a sweep, and 7 significant digits are
    # far more than an uncertainty needs
    # the noise's standard deviation to the power p, from its variance without a square root or a power where
    # p is even (a float32 ``x ** 4`` costs as much as a dozen multiplications over a frame)
    power = np.maximum(np.asarray(noise_var, np.float32), np.float32(0.0))
    power *= np.float32(intensity_scale * intensity_scale)
    if p == 1:
        power = np.sqrt(power, out=power)
    elif p == 4:
        power *= power
    q, v = np.float32(q1) * power, np.float32(v1) * power
    v *= power
    best, f_lo, f_hi = (np.asarray(a, np.float32) for a in (best, f_lo, f_hi))
    # 2 v / q = (2 v1 / q1) sigma^p, 0 for a noiseless camera
    power *= np.float32(2.0 * v1 / q1 if q1 > 0 else 0.0)
    gain = power
    var0, var_lo, var_hi = (measure_variance(a, q, v, gain) for a in (best, f_lo, f_hi))
    fit = vertex_sigma(f_lo, best, f_hi, var_lo, var0, var_hi, spacing_um, gaussian)
    n_floor = max(count - 3, 1)
    floor = (np.asarray(total, np.float32) - best - f_lo - f_hi) / np.float32(n_floor)
    wrong = wrong_peak_probability(best, floor, var0, measure_variance(floor, q, v, gain), n_floor)
    modes = np.zeros(wrong.shape, np.float32)
    if second is not None:
        f2 = np.asarray(second, np.float32)
        modes = wrong_peak_probability(best, f2, var0, measure_variance(f2, q, v, gain), 1)
        wrong = np.minimum(1.0, wrong + modes)
    if other_wrong is not None:
        wrong = np.maximum(wrong, other_wrong)
    sigma = np.sqrt(np.minimum(fit, range_um) ** 2 + wrong * range_um**2 / 12.0)
    return dict(sigma_um=sigma.astype(np.float32, copy=False), fit_um=fit.astype(np.float32, copy=False),
                wrong_peak=wrong.astype(np.float32, copy=False), floor=floor.astype(np.float32, copy=False),
                wrong_second=modes)


# Weights of the refined map's uncertainty (refined_uncertainty), fitted on the training textures of
# bench/realtex_data.py (grid search for 95 % within 2 sigma on every training case; the held-out textures were
# not used): the refinement averages the fine scale's noise over about 12 independent 5 x 5 windows
# (1 / sqrt(12) = 0.29), the coarse scale's point stays as noisy as measured and mixes more (1.5); half the
# height spread in the aggregation window is the texture-weighted mixing error; the neighbourhood's
# disagreement counts in full.
_NOISE_GAIN_FINE = 0.3
_NOISE_GAIN_COARSE = 1.5
_MIXING_GAIN = 0.5
_AGREEMENT_GAIN = 1.0
_AGREEMENT_WINDOW = 5
_MIN_SUPPORT = 0.25  # share of the agreement window that must hold measured points


def window_stds(values: np.ndarray, measured: np.ndarray, windows: tuple[int, ...]) -> list[np.ndarray]:
    """Standard deviation of ``values`` over the ``measured`` points (bool) of each box in ``windows`` (0 where
    a box holds none), float32; the boxes share the masked values and their squares."""
    weights = measured.astype(np.float32, copy=False)
    v = np.where(measured, values, np.float32(0.0)).astype(np.float32, copy=False)
    # with 0/1 weights, v * w == v and v * v * w == v * v exactly, so the weighted moments need no products
    squares = v * v

    def std(window: int) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            n = box_mean(weights, window)
            mean = box_mean(v, window)
            mean /= n
            var = box_mean(squares, window)
            var /= n
            var -= mean * mean
        # fmax takes 0 for the NaN of an empty box (0 / 0) as well as for negative cancellation
        return np.sqrt(np.fmax(var, np.float32(0.0), out=var), out=var)

    return [std(w) for w in windows]


def _agreement(raw_um: np.ndarray, refined_um: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RMS of ``raw_um - refined_um`` over the ``measured`` points of each ``_AGREEMENT_WINDOW`` box, and the
    share of the box that they fill."""
    diff = np.where(measured, raw_um - refined_um, np.float32(0.0)).astype(np.float32, copy=False)
    support = box_mean(measured.astype(np.float32, copy=False), _AGREEMENT_WINDOW)
    with np.errstate(divide="ignore", invalid="ignore"):
        diff *= diff
        agreement = box_mean(diff, _AGREEMENT_WINDOW)
        agreement /= support
    return np.sqrt(agreement, out=agreement), support


def refined_uncertainty(sigma_um: np.ndarray, raw_um: np.ndarray, refined_um: np.ndarray, measured: np.ndarray,
                        coarse: np.ndarray, window: int, coarse_window: int,
                        coarse_spread_um: np.ndarray) -> np.ndarray:
    """1-sigma uncertainty (µm) of a refined (outlier-cleaned, guided-filtered) height map.

    Three parts, added in quadrature:

    - the points' own noise (``sigma_um``, from :func:`peak_uncertainty`), as far as the refinement averages it
      (``_NOISE_GAIN_*``);
    - mixing: an aggregation window that spans several heights peaks at a texture-weighted mean of them, so
      half the spread of the refined heights over the window (``window`` for fine points, ``coarse_window``
      for those measured on the coarse grid); this also marks the band next to a height jump. For coarse
      points the spread is at least ``coarse_spread_um``, that of the coarse grid's own heights around the
      point (:func:`window_stds` over 3 x 3 coarse cells), which sees a jump whose other side the refinement
      dropped;
    - the neighbourhood's agreement: the RMS difference between the measured and the refined heights over
      ``_AGREEMENT_WINDOW`` pixels, which catches what the local model does not explain.

    ``measured`` is where ``raw_um`` holds a height, ``coarse`` where it came from the coarse grid.
    """
    # the coarse window's spread (17 px, the widest filter here) only where a point needs it
    spreads = window_stds(refined_um, measured, (window, coarse_window) if coarse.any() else (window,))
    mixing = np.where(coarse, np.maximum(spreads[1], coarse_spread_um), spreads[0]) if len(spreads) > 1 else spreads[0]
    del spreads
    agreement, support = _agreement(raw_um, refined_um, measured)
    total = np.where(coarse, np.float32(_NOISE_GAIN_COARSE), np.float32(_NOISE_GAIN_FINE)) * sigma_um
    total *= total
    mixing *= np.float32(_MIXING_GAIN)
    mixing *= mixing
    total += mixing
    agreement *= np.float32(_AGREEMENT_GAIN)
    agreement *= agreement
    total += agreement
    # A point that too few neighbours confirm has no agreement to show; on pure noise a few such points always
    # peak clearly by chance (the measure's noise has a heavier tail than the Gaussian bound assumes).
    confirmed = measured & (support >= _MIN_SUPPORT)
    sigma = np.where(confirmed, np.sqrt(total, out=total), np.where(measured, np.inf, np.nan))
    return sigma.astype(np.float32, copy=False)
