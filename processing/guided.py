"""Guided image filter (He, Sun, Tang), box-filter form, with optional per-pixel confidence weights.

opencv-python-headless ships no ``ximgproc``, so the filter is written here on a box mean. Besides a grey guide it
takes a multi-channel guide (He et al. Sect. 3.5, the colour case, with per-channel regularisation): shape from
focus passes the all-in-focus image together with the pixel coordinates, which makes the local model a plane
plus an intensity term, exact on sloped flat surfaces where a grey-guided filter would flatten the slope towards
its window mean at the image border.

References
----------
.. [1] K. He, J. Sun, X. Tang, "Guided image filtering", IEEE TPAMI 35 (2013) 1397-1409, Algorithm 1 and
       eq. 19-21.
.. [2] K. He, J. Sun, "Fast guided filter", arXiv:1505.00996 (2015).
"""

from __future__ import annotations

import cv2
import numpy as np

from processing._box import box_mean


def guided_filter(guide: np.ndarray, src: np.ndarray, radius: int, eps,
                  weights: np.ndarray | None = None, residual_floor: float | None = None,
                  subsample: int = 1) -> np.ndarray:
    """Edge-preserving smoothing of ``src`` with the local linear model ``q = a . guide + b`` ([1]_ eq. 1, 19).

    Parameters
    ----------
    guide : (H, W) or (H, W, C) ndarray of float, or a sequence of C (H, W) arrays
        Guidance image(s), e.g. the all-in-focus image scaled to [0, 1]; ``eps`` is in their squared units.
        At most 3 channels.
    src : (H, W) ndarray of float
        Image to filter (a depth map in µm). Values where ``weights`` is 0 are ignored and may be NaN.
    radius : int
        Window radius in pixels; the window is ``(2 * radius + 1)`` square.
    eps : float or sequence of C floats
        Regularisation of the slope ``a`` ([1]_ eq. 5, 19), one per guide channel: windows whose guide variance
        is well below ``eps`` are smoothed like a box filter, windows with strong guide structure follow it.
    weights : (H, W) ndarray of float, optional
        Non-negative confidence of each ``src`` value. The window statistics become weighted means, so a
        low-confidence point contributes little and a zero-weight point nothing; the per-window coefficients
        are averaged with the window's total weight ([1]_ eq. 8). ``None`` means uniform weights, which is
        exactly Algorithm 1 of [1]_.
    residual_floor : float, optional
        If given (in squared ``src`` units), each window's coefficients are averaged with the weight
        ``total_weight / (residual + residual_floor)``, where ``residual`` is the variance the window's linear
        model leaves unexplained. A pixel next to a crease (a ridge or valley) then takes its value from the
        windows that lie on its own side and fit well, instead of the mean of all windows, which would round
        the crease off. ``residual_floor`` is the residual variance regarded as noise. ``None`` averages with
        the total weight alone ([1]_ eq. 8).
    subsample : int, default 1
        Compute the coefficients on a grid reduced by this factor and upsample them ([2]_): about
        ``subsample**2`` times less work for smooth outputs such as depth maps. 1 is the exact filter.

    Returns
    -------
    (H, W) ndarray of float32
        The filtered image; NaN where a window holds no weight at all.

    Raises
    ------
    ValueError
        If shapes differ, ``radius`` is not a positive integer, an ``eps`` is not positive or a weight is
        negative or non-finite.
    """
    if isinstance(guide, (list, tuple)):
        channels = [np.asarray(g, dtype=np.float32) for g in guide]
    else:
        guide = np.asarray(guide, dtype=np.float32)
        if guide.ndim not in (2, 3):
            raise ValueError(f"guide must be (H, W) or (H, W, C), got shape {guide.shape}")
        channels = [guide] if guide.ndim == 2 else [np.ascontiguousarray(guide[..., c])
                                                    for c in range(guide.shape[2])]
    src = np.asarray(src)
    if any(g.shape != src.shape for g in channels):
        raise ValueError(f"guide shape {channels[0].shape} differs from src shape {src.shape}")
    if isinstance(radius, bool) or not isinstance(radius, (int, np.integer)) or radius < 1:
        raise ValueError(f"radius must be a positive integer, got {radius!r}")
    eps_c = np.broadcast_to(np.asarray(eps, dtype=np.float64), (len(channels),))
    if not (np.isfinite(eps_c).all() and (eps_c > 0).all()):
        raise ValueError(f"eps must be positive (one value or one per guide channel), got {eps!r}")
    if residual_floor is not None and not (np.isfinite(residual_floor) and residual_floor > 0):
        raise ValueError(f"residual_floor must be a positive number or None, got {residual_floor!r}")
    if isinstance(subsample, bool) or not isinstance(subsample, (int, np.integer)) or subsample < 1:
        raise ValueError(f"subsample must be a positive integer, got {subsample!r}")

    if weights is None:
        w = np.ones(src.shape, np.float32)
    else:
        w = np.asarray(weights, dtype=np.float32)
        if w.shape != src.shape:
            raise ValueError(f"weights shape {w.shape} differs from src shape {src.shape}")
        if not np.isfinite(w).all() or (w < 0).any():
            raise ValueError("weights must be finite and non-negative")
    support = w > 0
    # Filtering the offset from a reference value keeps the float32 covariance E[Ip] - E[I]E[p] from cancelling
    # when depths sit far from zero (stage coordinates of several mm).
    # (The median of every 4th row and column is as good a reference as the full one, at a sixteenth the cost.)
    sample = src[::4, ::4][support[::4, ::4]]
    ref = np.float32(np.median(sample)) if sample.size else np.float32(0.0)
    p = np.where(support, src - ref, 0.0).astype(np.float32, copy=False)

    if subsample == 1:
        coef, bias, ok = _coefficients(channels, p, w, 2 * int(radius) + 1, eps_c, residual_floor)
    else:
        # Fast guided filter ([2]_): coefficients on a grid reduced by ``subsample`` (block means, the weighted
        # source as the weighted block mean), upsampled bilinearly, applied to the full-resolution guide.
        h, wd = src.shape
        f = int(subsample)
        pad = ((0, (-h) % f), (0, (-wd) % f))
        small = (wd // f + (pad[1][1] > 0), h // f + (pad[0][1] > 0))

        def down(x: np.ndarray) -> np.ndarray:
            padded = np.pad(x, pad, mode="reflect") if pad[0][1] or pad[1][1] else x
            return cv2.resize(padded, small, interpolation=cv2.INTER_AREA)

        w_s = down(w)
        with np.errstate(divide="ignore", invalid="ignore"):
            p_s = np.where(w_s > 0, down(w * p) / w_s, 0.0).astype(np.float32, copy=False)
        r_s = max(1, int(round(radius / f)))
        coef, bias, ok = _coefficients([down(g) for g in channels], p_s, w_s, 2 * r_s + 1, eps_c, residual_floor)
        full = (wd + pad[1][1], h + pad[0][1])
        up = lambda x: cv2.resize(x, full, interpolation=cv2.INTER_LINEAR)[:h, :wd]  # noqa: E731
        coef, bias = [up(c) for c in coef], up(bias)
        ok = up(ok.astype(np.float32, copy=False)) > 0
    out = bias
    for c, g in zip(coef, channels):
        c *= g  # the coefficient maps are this call's own
        out += c
    out[~ok] = np.nan
    out += ref
    return out.astype(np.float32, copy=False)


def _coefficients(channels: list[np.ndarray], p: np.ndarray, w: np.ndarray, size: int, eps_c: np.ndarray,
                  residual_floor: float | None) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Window-averaged linear coefficients ``(mean a_c, mean b)`` of the weighted guided filter, and the mask of
    pixels whose windows hold any weight ([1]_ eq. 5-8, 19-21)."""
    pw = p * w
    w_sum = box_mean(w, size)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(w_sum > 0, 1.0 / w_sum, 0.0).astype(np.float32, copy=False)
        mean = lambda x: box_mean(x, size) * inv  # noqa: E731  (weighted window mean)
        wi = [w * g for g in channels]
        mu = [mean(x) for x in wi]
        mean_p = mean(pw)
        cov_ip = [mean(g * pw) - m * mean_p for g, m in zip(channels, mu)]
        n = len(channels)
        sigma = [[None] * n for _ in range(n)]
        for i in range(n):
            for j in range(i, n):
                sigma[i][j] = sigma[j][i] = mean(wi[i] * channels[j]) - mu[i] * mu[j]
            sigma[i][i] = np.maximum(sigma[i][i], 0.0) + np.float32(eps_c[i])
        a = _solve_symmetric(sigma, cov_ip)
        b = mean_p - sum(ai * m for ai, m in zip(a, mu))
        win_w = w_sum
        if residual_floor is not None:
            # Residual variance of the window's least-squares fit: var(p) - a . cov(I, p).
            res = np.maximum(mean(pw * p) - mean_p * mean_p - sum(ai * c for ai, c in zip(a, cov_ip)), 0.0)
            win_w = w_sum / (res + np.float32(residual_floor))
        coef_w = box_mean(win_w, size)
        ok = coef_w > 0
        norm = np.where(ok, 1.0 / coef_w, 0.0).astype(np.float32, copy=False)
        coef = [box_mean(ai * win_w, size) * norm for ai in a]
        bias = box_mean(b * win_w, size) * norm
    return coef, bias, ok


def _solve_symmetric(m: list[list[np.ndarray]], v: list[np.ndarray]) -> list[np.ndarray]:
    """Per-pixel solution of ``m a = v`` for a symmetric positive definite 1x1, 2x2 or 3x3 ``m`` (Cramer)."""
    n = len(v)
    if n == 1:
        return [v[0] / m[0][0]]
    if n == 2:
        det = m[0][0] * m[1][1] - m[0][1] * m[0][1]
        return [(v[0] * m[1][1] - v[1] * m[0][1]) / det, (v[1] * m[0][0] - v[0] * m[0][1]) / det]
    if n == 3:
        c00 = m[1][1] * m[2][2] - m[1][2] * m[1][2]
        c01 = m[0][2] * m[1][2] - m[0][1] * m[2][2]
        c02 = m[0][1] * m[1][2] - m[0][2] * m[1][1]
        c11 = m[0][0] * m[2][2] - m[0][2] * m[0][2]
        c12 = m[0][1] * m[0][2] - m[0][0] * m[1][2]
        c22 = m[0][0] * m[1][1] - m[0][1] * m[0][1]
        det = m[0][0] * c00 + m[0][1] * c01 + m[0][2] * c02
        return [(c00 * v[0] + c01 * v[1] + c02 * v[2]) / det,
                (c01 * v[0] + c11 * v[1] + c12 * v[2]) / det,
                (c02 * v[0] + c12 * v[1] + c22 * v[2]) / det]
    raise ValueError(f"guide may have at most 3 channels, got {n}")
