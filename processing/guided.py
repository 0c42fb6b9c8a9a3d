"""Guided image filter (He, Sun, Tang), box-filter form, with optional per-pixel confidence weights.

opencv-python-headless ships no ``ximgproc``, so the filter is written here on a box mean.

References
----------
.. [1] K. He, J. Sun, X. Tang, "Guided image filtering", IEEE TPAMI 35 (2013) 1397-1409, Algorithm 1.
"""

from __future__ import annotations

import numpy as np

from processing._box import box_mean


def guided_filter(guide: np.ndarray, src: np.ndarray, radius: int, eps: float,
                  weights: np.ndarray | None = None) -> np.ndarray:
    """Edge-preserving smoothing of ``src`` with the local linear model ``q = a * guide + b`` ([1]_ eq. 1).

    Parameters
    ----------
    guide : (H, W) ndarray of float
        Guidance image, e.g. the all-in-focus image scaled to [0, 1]; ``eps`` is in its squared units.
    src : (H, W) ndarray of float
        Image to filter (a depth map in µm). Values where ``weights`` is 0 are ignored and may be NaN.
    radius : int
        Window radius in pixels; the window is ``(2 * radius + 1)`` square.
    eps : float
        Regularisation of the slope ``a`` ([1]_ eq. 5): windows whose guide variance is well below ``eps`` are
        smoothed like a box filter, windows with strong guide structure keep the guide's edges.
    weights : (H, W) ndarray of float, optional
        Non-negative confidence of each ``src`` value. The window statistics of [1]_ eq. 5-6 become weighted
        means, so a low-confidence point contributes little and a zero-weight point nothing; the per-window
        coefficients are averaged with the window's total weight ([1]_ eq. 8). ``None`` means uniform weights,
        which is exactly Algorithm 1 of [1]_.

    Returns
    -------
    (H, W) ndarray of float32
        The filtered image; NaN where a window holds no weight at all.

    Raises
    ------
    ValueError
        If shapes differ, ``radius`` is not a positive integer, ``eps`` is not positive or a weight is negative
        or non-finite.
    """
    guide = np.asarray(guide)
    src = np.asarray(src)
    if guide.ndim != 2:
        raise ValueError(f"guide must be 2-D, got shape {guide.shape}")
    if src.shape != guide.shape:
        raise ValueError(f"src shape {src.shape} differs from guide shape {guide.shape}")
    if isinstance(radius, bool) or not isinstance(radius, (int, np.integer)) or radius < 1:
        raise ValueError(f"radius must be a positive integer, got {radius!r}")
    if not (np.isfinite(eps) and eps > 0):
        raise ValueError(f"eps must be a positive number, got {eps!r}")
    size = 2 * int(radius) + 1
    box = lambda x: box_mean(x, size)  # noqa: E731

    guide = guide.astype(np.float32, copy=False)
    if weights is None:
        w = np.ones(src.shape, np.float32)
        p = src.astype(np.float32)
    else:
        w = np.asarray(weights, dtype=np.float32)
        if w.shape != src.shape:
            raise ValueError(f"weights shape {w.shape} differs from src shape {src.shape}")
        if not np.isfinite(w).all() or (w < 0).any():
            raise ValueError("weights must be finite and non-negative")
        p = np.where(w > 0, src, 0.0).astype(np.float32)
    # Filtering the offset from a reference value keeps the float32 covariance E[Ip] - E[I]E[p] from cancelling
    # when depths sit far from zero (stage coordinates of several mm).
    support = w > 0
    ref = np.float32(np.median(p[support])) if support.any() else np.float32(0.0)
    p = np.subtract(p, ref, out=p)
    p *= w

    w_sum = box(w)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(w_sum > 0, 1.0 / w_sum, 0.0).astype(np.float32)
        wi = w * guide
        mean_i = box(wi) * inv
        mean_p = box(p) * inv
        var_i = box(wi * guide) * inv - mean_i * mean_i
        cov_ip = box(p * guide) * inv - mean_i * mean_p
        a = cov_ip / (np.maximum(var_i, 0.0) + np.float32(eps))
        b = mean_p - a * mean_i
        coef_w = box(w_sum)
        out = (box(a * w_sum) * guide + box(b * w_sum)) / coef_w
    out[~(coef_w > 0)] = np.nan
    out += ref
    return out.astype(np.float32, copy=False)
