"""Sub-pixel translation of every frame of a burst against its first frame."""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from ._checks import check_burst

# Pre-smoothing for the refinement: aliasing makes frames differ by more than a translation; a sigma of one
# input pixel damps the aliased band so it biases the estimate less (0.0053 -> 0.0038 px RMS, docs/superres.md).
_SMOOTH_SIGMA_PX = 1.0
# Below this phase-correlation peak the two frames do not share enough content to be registered.
_MIN_RESPONSE = 0.05
_MAX_ITER = 50
_TOL_PX = 1e-4


class RegistrationError(ValueError):
    """A frame could not be registered against the reference; the message names the frame and why."""


def register(frames, *, max_shift_px: float | None = None) -> np.ndarray:
    """Sub-pixel translation of each frame relative to frame 0.

    Coarse estimate by windowed phase correlation, refined by Gauss-Newton (Lucas-Kanade with the efficient
    second-order gradient of Benhimane & Malis) on cubic-spline warped, lightly smoothed frames over the region that
    both frames see.

    Parameters
    ----------
    frames : (K, H, W) array_like or sequence of 2-D arrays
        The burst, K >= 2, one shape and dtype.
    max_shift_px : float, optional
        Largest offset accepted, in input pixels. Default: a quarter of the shorter frame side.

    Returns
    -------
    ndarray
        (K, 2) float64 offsets ``(dx, dy)`` in input pixels; row 0 is ``(0, 0)``. The content of frame ``k`` is
        displaced by ``+(dx, dy)``: ``frames[k][y + dy, x + dx] ~ frames[0][y, x]``.

    Raises
    ------
    RegistrationError
        (a ``ValueError``) naming the frame whose offset exceeds ``max_shift_px``, whose phase-correlation peak
        is too weak to trust (no common content), or whose refinement diverged.

    References
    ----------
    C. D. Kuglin, D. C. Hines, "The phase correlation image alignment method", 1975; B. D. Lucas, T. Kanade, "An
    iterative image registration technique", IJCAI 1981; S. Benhimane, E. Malis, "Real-time image-based tracking
    of planes using efficient second-order minimization", IROS 2004.
    """
    stack = check_burst(frames)
    rows, cols = stack.shape[1:]
    limit = 0.25 * min(rows, cols) if max_shift_px is None else float(max_shift_px)
    if not (np.isfinite(limit) and limit > 0):
        raise ValueError(f"max_shift_px must be a positive number, got {max_shift_px!r}")
    lo, hi = np.percentile(stack[0], [1, 99])
    stack = ((stack - np.float32(lo)) / np.float32(max(float(hi - lo), 1e-12))).astype(np.float32)
    window = cv2.createHanningWindow((cols, rows), cv2.CV_32F)
    smooth = np.stack([cv2.GaussianBlur(f, (0, 0), _SMOOTH_SIGMA_PX) for f in stack])
    ref = smooth[0]
    gy_ref, gx_ref = np.gradient(ref)
    coeffs = [None] + [ndimage.spline_filter(f, order=3, mode="mirror", output=np.float32) for f in smooth[1:]]
    out = np.zeros((len(stack), 2))
    for k in range(1, len(stack)):
        (dx, dy), response = cv2.phaseCorrelate(stack[0], stack[k], window)
        if response < _MIN_RESPONSE:
            raise RegistrationError(
                f"frames[{k}]: phase-correlation peak {response:.3f} < {_MIN_RESPONSE}; the frame shares too "
                "little content with frames[0] to be registered")
        d = _refine(ref, gx_ref, gy_ref, coeffs[k], np.array([dx, dy]), limit, k)
        if np.hypot(*d) > limit:
            raise RegistrationError(f"frames[{k}]: offset ({d[0]:.2f}, {d[1]:.2f}) px exceeds max_shift_px={limit:g}")
        out[k] = d
    return out


def _spline_shift(coeffs: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``img(x + d)`` from the cubic B-spline coefficients of ``img``; wrong within |d| + 2 px of the edges (callers crop).

    Exact cubic-spline interpolation: ``cv2.remap`` quantises positions to 1/32 px, a bias larger than the
    registration goal.
    """
    n = np.floor(d).astype(int)
    t = d - n
    rolled = np.roll(coeffs, (-n[1], -n[0]), axis=(0, 1))
    kx, ky = (np.array([(1 - u) ** 3, 3 * u**3 - 6 * u**2 + 4, -3 * u**3 + 3 * u**2 + 3 * u + 1, u**3],
                       dtype=np.float32) / 6 for u in t)
    return cv2.sepFilter2D(rolled, cv2.CV_32F, kx, ky, anchor=(1, 1), borderType=cv2.BORDER_REFLECT101)


def _refine(ref, gx_ref, gy_ref, coeffs, d, limit, k):
    rows, cols = ref.shape
    for _ in range(_MAX_ITER):
        if not np.all(np.isfinite(d)) or np.hypot(*d) > limit + 2:
            raise RegistrationError(f"frames[{k}]: offset ({d[0]:.2f}, {d[1]:.2f}) px exceeds max_shift_px={limit:g}")
        m = int(np.ceil(np.abs(d).max())) + 3
        if 2 * m >= min(rows, cols) - 4:
            raise RegistrationError(f"frames[{k}]: offset ({d[0]:.2f}, {d[1]:.2f}) px leaves no overlap with frames[0]")
        warped = _spline_shift(coeffs, d)
        gy_w, gx_w = np.gradient(warped)
        sl = (slice(m, rows - m), slice(m, cols - m))
        gx = 0.5 * (gx_ref[sl] + gx_w[sl]).astype(np.float64)
        gy = 0.5 * (gy_ref[sl] + gy_w[sl]).astype(np.float64)
        e = (warped[sl] - ref[sl]).astype(np.float64)
        h = np.array([[np.sum(gx * gx), np.sum(gx * gy)], [np.sum(gx * gy), np.sum(gy * gy)]])
        if np.linalg.cond(h) > 1e8:
            raise RegistrationError(f"frames[{k}]: no texture to register (gradient matrix singular)")
        step = np.linalg.solve(h, [np.sum(gx * e), np.sum(gy * e)])
        # warped(x) = img(x + d) ~ ref(x + step): the frame sits at d - step.
        d = d - step
        if np.abs(step).max() < _TOL_PX:
            return d
    raise RegistrationError(f"frames[{k}]: refinement did not converge in {_MAX_ITER} iterations")
