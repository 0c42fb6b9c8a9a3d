"""Classical multi-frame super-resolution: shift-and-add, then a robust MAP estimate (Farsiu et al. 2004)."""

from __future__ import annotations

import math

import cv2
import numba
import numpy as np
import torch

from ._checks import check_burst, check_scale, check_shifts, resolve_device
from .forward import axis_kernels

# Charbonnier smoothing of |.|: a differentiable L1 that L-BFGS can minimise; far below the noise of 8-bit frames.
_EPS = 1e-3

# The CPU kernels of the solver: one pass over the grid each instead of torch's one pass per elementwise operation
# (the prior was ~84 passes over the 17 MB x4 grid per evaluation). fastmath lets LLVM vectorise the sums and the
# square roots; error_model="numpy" drops the zero-division checks that would stop it; the cache keeps the ~10 s of
# compilation to the first call after an install.
_JIT = dict(parallel=True, fastmath=True, cache=True, error_model="numpy")


def shift_and_add(frames, shifts_px, scale: int) -> np.ndarray:
    """Shift-and-add: every input pixel dropped onto the nearest output pixel its frame's offset maps it to.

    Output pixels that no input pixel reaches take the bicubic interpolation of frame 0. The result is the burst's
    samples of the blurred scene ``B x`` (Farsiu et al. 2004, section IV), the starting point of the MAP solver.

    Parameters
    ----------
    frames : (K, H, W) array_like or sequence of 2-D arrays
        The burst (K >= 1).
    shifts_px : array_like
        (K, 2) offsets ``(dx, dy)`` in input pixels, as returned by :func:`processing.superres.register`.
    scale : int
        Output pixels per input pixel, 2 to 8.

    Returns
    -------
    ndarray
        (H * scale, W * scale) float32 image in the input's intensity scale; median of the samples per pixel
        would be more robust, the mean is used because the burst is short.

    References
    ----------
    S. Farsiu, M. D. Robinson, M. Elad, P. Milanfar, "Fast and robust multiframe super resolution", IEEE Trans.
    Image Process. 13(10), 2004, section IV.
    """
    stack = check_burst(frames, min_frames=1)
    scale = check_scale(scale)
    shifts = check_shifts(shifts_px, len(stack))
    return _shift_and_add(stack, shifts, scale)


def _robust_and_slope(r: torch.Tensor, root: torch.Tensor, eps2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Charbonnier value summed, and its derivative (written over ``r``); ``root`` is scratch space."""
    torch.addcmul(eps2, r, r, out=root).sqrt_()  # twice as fast as torch.hypot on CPU
    value = root.sum() - _EPS * r.numel()
    return value, r.div_(root)


def _btv_torch(x: torch.Tensor, drs: np.ndarray, dcs: np.ndarray, weights: np.ndarray, grad: torch.Tensor,
               scratch: torch.Tensor) -> torch.Tensor:
    """:func:`_btv_add` in torch's operations (CUDA): per offset pair, differences over the grid's interior."""
    rows_hr, cols_hr = x.shape
    eps2 = torch.tensor(_EPS**2, device=x.device)
    prior = x.new_zeros(())
    half = drs.size // 2  # the pairs (dr, dc) > (0, 0), each once
    for dr, dc, w in zip(drs[half:].tolist(), dcs[half:].tolist(), weights[half:].tolist()):
        # Not a periodic roll: no pair wraps across the border.
        near = (slice(dr, rows_hr), slice(max(dc, 0), cols_hr + min(dc, 0)))
        far = (slice(0, rows_hr - dr), slice(max(-dc, 0), cols_hr + min(-dc, 0)))
        shape = (rows_hr - dr, cols_hr - abs(dc))
        diff, root = (buf[:shape[0] * shape[1]].view(shape) for buf in scratch)
        value, slope = _robust_and_slope(torch.sub(x[near], x[far], out=diff), root, eps2)
        prior = prior + w * value
        grad[near].add_(slope, alpha=w)
        grad[far].sub_(slope, alpha=w)
    return prior


def _shift_and_add(stack: np.ndarray, shifts: np.ndarray, scale: int) -> np.ndarray:
    k, rows, cols = stack.shape
    out_rows, out_cols = rows * scale, cols * scale
    acc = np.zeros((out_rows, out_cols), np.float32)
    count = np.zeros((out_rows, out_cols), np.float32)
    for frame, (dx, dy) in zip(stack, shifts):
        # Pixel (i, j) of this frame saw the scene at input coordinate (i - dy, j - dx), i.e. output pixel
        # floor(scale * (i - dy + 0.5)) = scale * i + floor(scale * (0.5 - dy)): the frame lands on a regular
        # sub-lattice of the output grid (round half up: at even scales input pixel centres fall exactly between
        # output pixels).
        src, dst = [], []
        for n, d in ((rows, dy), (cols, dx)):
            c = int(np.floor(scale * (0.5 - d)))
            i0, i1 = max(0, -(c // scale)), min(n, (scale * n - 1 - c) // scale + 1)
            src.append(slice(i0, max(i0, i1)))
            dst.append(slice(scale * i0 + c, scale * max(i0, i1) + c, scale))
        acc[tuple(dst)] += frame[tuple(src)]
        count[tuple(dst)] += 1.0
    fill = cv2.resize(stack[0], (out_cols, out_rows), interpolation=cv2.INTER_CUBIC)
    return np.where(count > 0, acc / np.maximum(count, 1.0), fill).astype(np.float32)


def map_super_resolve(frames, shifts_px, scale: int, *, psf_sigma_px: float = 0.3, data_norm: str = "l1",
                      lambda_btv: float = 0.05, alpha: float = 0.7, btv_radius: int = 2, n_iter: int = 20,
                      solve_scale: int | None = None, device: str | torch.device | None = None) -> np.ndarray:
    """Robust maximum-a-posteriori super-resolution with an explicit forward model and bilateral TV prior.

    Minimises over the output image ``x``::

        sum_k || D B S_k x - y_k ||_p  +  lambda_btv * sum_{l,m} alpha^(|l|+|m|) || x - S_x^l S_y^m x ||_1

    (Farsiu et al. 2004, eq. 22) where ``S_k`` shifts by frame ``k``'s offset, ``B`` is the Gaussian PSF and the
    pixel's area integration, ``D`` decimates (:mod:`processing.superres.forward`). ``D B S_k`` is applied as the
    separable spatial kernels of :func:`processing.superres.forward.axis_kernels` on an output grid with a margin
    that holds every observed sample's support, so nothing wraps around. ``|.|`` is made differentiable
    (Charbonnier, eps = 1e-3 of the intensity range) and minimised by L-BFGS, started from :func:`shift_and_add`.
    One frame is allowed: it is the single-frame baseline of the same solver.

    Parameters
    ----------
    frames : (K, H, W) array_like or sequence of 2-D arrays
        The burst (K >= 1).
    shifts_px : array_like
        (K, 2) offsets ``(dx, dy)`` in input pixels (:func:`processing.superres.register`).
    scale : int
        Output pixels per input pixel, 2 to 8.
    psf_sigma_px : float
        Gaussian optical PSF sigma in input pixels.
    data_norm : {"l1", "l2"}
        Norm of the data term: L1 is robust to outliers and registration errors (Farsiu's choice), L2 is the
        Gaussian-noise likelihood.
    lambda_btv : float
        Weight of the prior, for intensities scaled to [0, 1] (the input is rescaled internally).
    alpha : float
        Spatial decay of the bilateral TV weights, 0 < alpha <= 1.
    btv_radius : int
        P, the largest shift of the bilateral TV.
    n_iter : int
        L-BFGS iterations.
    solve_scale : int, optional
        Scale the MAP problem is solved at (default ``scale``); below ``scale`` its result is resampled
        bicubically. Four frames hold about 2x the samples per axis, so solving a x4 output at 2 loses little
        (measured 0.0-0.6 dB) at a quarter of the unknowns (docs/superres.md).
    device : str or torch.device, optional
        Where to compute; default CUDA when available, else CPU.

    Returns
    -------
    ndarray
        (H * scale, W * scale) float32 image in the input's intensity scale.

    References
    ----------
    S. Farsiu, M. D. Robinson, M. Elad, P. Milanfar, "Fast and robust multiframe super resolution", IEEE Trans.
    Image Process. 13(10), 2004, eqs. (1), (22)-(24).
    """
    stack = check_burst(frames, min_frames=1)
    scale = check_scale(scale)
    shifts = check_shifts(shifts_px, len(stack))
    if data_norm not in ("l1", "l2"):
        raise ValueError(f"data_norm must be 'l1' or 'l2', got {data_norm!r}")
    for name, value, ok in (("psf_sigma_px", psf_sigma_px, psf_sigma_px >= 0),
                            ("lambda_btv", lambda_btv, lambda_btv >= 0),
                            ("alpha", alpha, 0 < alpha <= 1)):
        if not (np.isfinite(value) and ok):
            raise ValueError(f"{name} out of range, got {value!r}")
    if not (isinstance(btv_radius, int) and btv_radius >= 1):
        raise ValueError(f"btv_radius must be a positive integer, got {btv_radius!r}")
    if not (isinstance(n_iter, int) and n_iter >= 0):
        raise ValueError(f"n_iter must be a non-negative integer, got {n_iter!r}")
    if solve_scale is not None and not (isinstance(solve_scale, int) and 2 <= solve_scale <= scale):
        raise ValueError(f"solve_scale must be an integer from 2 to scale={scale}, got {solve_scale!r}")
    if solve_scale is not None and solve_scale < scale:
        rows, cols = stack.shape[1:]
        coarse = map_super_resolve(stack, shifts, solve_scale, psf_sigma_px=psf_sigma_px, data_norm=data_norm,
                                   lambda_btv=lambda_btv, alpha=alpha, btv_radius=btv_radius, n_iter=n_iter,
                                   device=device)
        return cv2.resize(coarse, (cols * scale, rows * scale), interpolation=cv2.INTER_CUBIC)
    dev = resolve_device(device)

    lo, hi = float(stack.min()), float(stack.max())
    span = hi - lo if hi > lo else 1.0
    y = (stack - lo) / span
    k, rows, cols = y.shape
    op = _SeparableOperator(shifts, scale, psf_sigma_px, rows, cols, dev)
    m = op.margin
    x0 = np.pad(_shift_and_add(y, shifts, scale), m * scale, mode="edge")
    x = torch.from_numpy(x0).to(dev)
    # Observations in the (row, frame, column) layout of the operator's output.
    y_t = torch.from_numpy(np.ascontiguousarray(y.transpose(1, 0, 2))).to(dev)
    # All (2P + 1)^2 - 1 neighbour offsets in row-major order: the first half are the negatives of the second.
    drs, dcs = (a.ravel() for a in np.mgrid[-btv_radius:btv_radius + 1, -btv_radius:btv_radius + 1])
    drs, dcs = (np.delete(a, a.size // 2) for a in (drs, dcs))
    weights = lambda_btv * alpha ** (np.abs(drs) + np.abs(dcs)) / float(x.numel())
    n_obs = float(k * rows * cols)
    eps2 = torch.tensor(_EPS**2, device=dev)
    # Scratch space for the torch prior's differences, reused over offsets and evaluations rather than allocating
    # two output-sized arrays per offset.
    scratch = None if op.jit else x.new_empty((2, x.numel()))
    r_root = y_t.new_empty(y_t.shape)
    # The compiled kernels follow torch's thread setting (numba's own default is every core).
    numba.set_num_threads(min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))

    # Value and gradient by hand: autograd would keep every temporary of the output grid alive, several times
    # the memory and twice the time at x4.
    def objective(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r = op.forward(x) - y_t
        if data_norm == "l1":
            data, slope = _robust_and_slope(r, r_root, eps2)
        else:
            data, slope = 0.5 * (r * r).sum() / _EPS, r / _EPS
        grad = op.adjoint(slope.div_(n_obs))  # scaled on the input grid: fewer pixels than the output's
        if op.jit:
            prior = _btv_add(x.detach().numpy(), drs, dcs, weights, _EPS, grad.numpy())
        else:
            prior = _btv_torch(x.detach(), drs, dcs, weights, grad, scratch)
        return data / n_obs + prior, grad

    if n_iter:
        _lbfgs(objective, x, n_iter, jit=op.jit)
    r0 = m * scale
    out = x.detach()[r0:r0 + rows * scale, r0:r0 + cols * scale].cpu().numpy()
    return (out * span + lo).astype(np.float32)


# L-BFGS's pairs: 5 instead of 10 gave the same PSNR to 0.01 dB on the training images at x2 and x4 (measured with
# torch's L-BFGS), for less work per iteration.
_HISTORY = 5
# Armijo's sufficient decrease and the most step reductions per iteration (Nocedal & Wright, section 3.1).
_ARMIJO = 1e-4
_MAX_BACKTRACK = 10


def _lbfgs(objective, x: torch.Tensor, n_iter: int, history: int = _HISTORY, jit: bool = True) -> int:
    """Minimise ``objective`` (value and gradient at ``x``) over ``x`` in place by ``n_iter`` L-BFGS iterations.

    The two-loop recursion (Nocedal & Wright 2006, algorithm 7.4) is linear in the gradient and the stored pairs, so
    it runs on their inner products (:func:`_two_loop`, on ``(2m + 1)^2`` numbers), and the grid is passed over
    twice per iteration: once to form the direction and step along it, once to store the new pair and gradient while
    taking their inner products with every stored vector (:func:`_step_along`, :func:`_store_pair`: one compiled
    pass each on the CPU). The textbook form makes ``4m`` passes of dot products and updates, and torch's L-BFGS
    also clones the point and the gradient per line-search step (25 evaluations on this solver's 20 iterations).

    Line search: the quasi-Newton step ``t = 1``, reduced by quadratic interpolation (to 0.1-0.5 of itself) until
    Armijo's condition holds; a pair with ``s.y <= 0`` is not stored. Without pairs (the first step, or after a
    direction that does not descend) the step is ``-g / |g|_1``, as torch's; the stored pair then sets the scale
    ``s.y / y.y``. ``jit``: the compiled passes (CPU tensors only), else torch's operations. Returns the number of
    evaluations.
    """
    rows = 2 * history + 1
    point = x.view(-1)
    # Rows 0..m-1 hold s, m..2m-1 the matching y, the last row the current gradient.
    mem = x.new_zeros((rows, x.numel()))
    gram = np.zeros((rows, rows))  # inner products of mem's rows, float64
    stored: list[int] = []  # slots of the pairs in use, oldest first
    direction = torch.empty_like(point)
    value, g = objective(x)
    value, evaluations = float(value), 1
    mem[-1].copy_(g.reshape(-1))
    gram[-1, -1] = float(mem[-1] @ mem[-1])
    for _ in range(n_iter):
        coef = _two_loop(gram, stored, history)
        slope = -float(coef @ gram[:, -1])  # g.d from the inner products, d = -mem^T coef
        if not slope < 0:  # rounding or a poor pair: start again from the gradient
            stored.clear()
            coef = _two_loop(gram, stored, history)
            slope = -gram[-1, -1]
        step = 1.0 if stored else min(1.0, 1.0 / float(mem[-1].abs().sum()))
        _step_along(mem, coef, step, direction, point, jit)
        for _ in range(_MAX_BACKTRACK):
            new_value, new_grad = objective(x)
            new_value, evaluations = float(new_value), evaluations + 1
            if new_value <= value + _ARMIJO * step * slope:
                break
            # Minimum of the parabola through the value, the slope and the new value (NaN: halve).
            curvature = new_value - value - slope * step
            trial = -slope * step**2 / (2 * curvature) if math.isfinite(curvature) and curvature > 0 else 0.5 * step
            trial = min(max(trial, 0.1 * step), 0.5 * step)
            point.add_(direction, alpha=trial - step)
            step = trial
        else:
            point.add_(direction, alpha=-step)  # no decrease along this direction: stay at the best point
            return evaluations
        value = new_value
        slot = stored.pop(0) if len(stored) == history else len(stored)
        new = [slot, history + slot, rows - 1]
        dots = _store_pair(mem, slot, history, direction, step, new_grad.reshape(-1), jit)
        gram[:, new], gram[new, :] = dots, dots.T
        if gram[slot, history + slot] > 0:
            stored.append(slot)
    return evaluations


def _step_along(mem: torch.Tensor, coef: np.ndarray, step: float, direction: torch.Tensor,
                point: torch.Tensor, jit: bool) -> None:
    """``direction = -mem^T coef``, then ``point += step * direction``."""
    if jit:
        _step_along_cpu(mem.numpy(), -coef.astype(np.float32), np.float32(step), direction.numpy(), point.numpy())
    else:
        torch.mv(mem.T, torch.from_numpy(-coef).to(mem), out=direction)
        point.add_(direction, alpha=step)


def _store_pair(mem: torch.Tensor, slot: int, history: int, direction: torch.Tensor, step: float,
                new_grad: torch.Tensor, jit: bool) -> np.ndarray:
    """Rows ``slot`` and ``history + slot`` of ``mem`` := ``s = step * direction``, ``y = new_grad - mem[-1]``; the
    last row := ``new_grad``. Returns the (rows, 3) float64 inner products of every row with these three."""
    if jit:
        return _store_pair_cpu(mem.numpy(), slot, history + slot, direction.numpy(), np.float32(step),
                               new_grad.numpy())
    torch.mul(direction, step, out=mem[slot])
    torch.sub(new_grad, mem[-1], out=mem[history + slot])
    mem[-1].copy_(new_grad)
    return torch.stack([mem @ mem[i] for i in (slot, history + slot, -1)], 1).double().cpu().numpy()


def _two_loop(gram: np.ndarray, stored: list[int], history: int) -> np.ndarray:
    """Coefficients ``c`` of the L-BFGS direction ``-sum_u c_u mem[u]`` (Nocedal & Wright, algorithm 7.4).

    ``q`` and ``r`` of the textbook recursion are kept as coefficients over the rows of the history (s, y and the
    gradient); every inner product it needs is a row of ``gram`` times them.
    """
    coef = np.zeros(len(gram))
    coef[-1] = 1.0  # q = g
    alphas = []
    for p in reversed(stored):
        alphas.append(coef @ gram[p] / gram[p, history + p])
        coef[history + p] -= alphas[-1]
    if stored:
        newest = stored[-1] + history
        coef *= gram[stored[-1], newest] / gram[newest, newest]  # H0 = (s.y / y.y) I
    for p, alpha in zip(stored, reversed(alphas)):
        coef[p] += alpha - coef @ gram[history + p] / gram[p, history + p]
    return coef


class _SeparableOperator:
    """``D B S_k`` of every frame as two strided 1-D passes of short kernels (:func:`forward.axis_kernels`).

    The high-resolution grid carries a margin of ``margin`` input pixels on every side, so each observed sample's
    kernel lies inside it; only observed samples are computed, so nothing wraps around. This replaced the
    Fourier form (two complex transforms of the output grid and several complex passes per frame); the whole
    x4 solve of 4 x 512^2 frames went from 27-31 s to 7-8 s of one core (docs/superres.md).
    """

    def __init__(self, shifts: np.ndarray, scale: int, psf_sigma_px: float, rows: int, cols: int,
                 dev: torch.device, jit: bool | None = None) -> None:
        self.scale, self.rows, self.cols = scale, rows, cols
        # The compiled kernels on the CPU; torch's operations elsewhere (CUDA), and on the CPU when asked for, which
        # is how the tests hold the two against each other.
        self.jit = dev.type == "cpu" if jit is None else jit
        (ty0, wy), (tx0, wx) = (axis_kernels(scale, shifts[:, i], psf_sigma_px) for i in (1, 0))
        # Row taps padded to whole blocks of `scale`: the adjoint adds them block by block.
        wy = np.pad(wy, ((0, 0), (0, -wy.shape[1] % scale)))
        # Margin: tap ranges i*scale + t0 ... i*scale + t0 + L - 1 of the first and last samples stay on the grid.
        self.margin = max(1, *(max(-(t0 // scale), -(-(t0 + w.shape[1]) // scale) - 1)
                               for t0, w in ((ty0, wy), (tx0, wx))))
        base = self.margin * scale
        self.y0, self.x0 = base + ty0, base + tx0
        self.wy, self.wx = torch.from_numpy(wy).to(dev), torch.from_numpy(wx).to(dev)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(rows, K, cols) predicted frames of the (rows_hr, cols_hr) grid ``x``."""
        s, rows, cols = self.scale, self.rows, self.cols
        if self.jit:
            return torch.from_numpy(_forward_cpu(x.detach().contiguous().numpy(), self.wy.numpy(), self.wx.numpy(),
                                                 self.y0, self.x0, s, rows, cols))
        (k, ly), lx = self.wy.shape, self.wx.shape[1]
        cols_hr = x.shape[1]
        x = x.contiguous()
        # Both passes read overlapping windows in place (as_strided); along rows a batched product with all
        # frames' kernels at once, along the contiguous axis one product per frame.
        windows = x.as_strided((rows, ly, cols_hr), (s * cols_hr, cols_hr, 1), x.storage_offset() + self.y0 * cols_hr)
        by_rows = torch.matmul(self.wy, windows)  # (rows, K, cols_hr)
        windows = by_rows.as_strided((rows, k, cols, lx), (k * cols_hr, cols_hr, s, 1), self.x0)
        return torch.matmul(windows, self.wx[:, :, None]).squeeze(-1)

    def adjoint(self, r: torch.Tensor) -> torch.Tensor:
        """Transpose of :meth:`forward`: (rows, K, cols) residuals onto the high-resolution grid."""
        s, rows, cols = self.scale, self.rows, self.cols
        (k, ly), lx = self.wy.shape, self.wx.shape[1]
        rows_hr, cols_hr = (rows + 2 * self.margin) * s, (cols + 2 * self.margin) * s
        if self.jit:
            return torch.from_numpy(_adjoint_cpu(r.contiguous().numpy(), self.wy.numpy(), self.wx.numpy(), self.y0,
                                                 self.x0, s, rows_hr, cols_hr))
        by_rows = r.new_zeros((rows, k, cols_hr))
        for t in range(lx):
            by_rows[:, :, self.x0 + t:self.x0 + t + s * (cols - 1) + 1:s].addcmul_(self.wx[:, t, None], r)
        taps = torch.matmul(self.wy.T, by_rows)  # (rows, Ly, cols_hr): tap t of sample i lands on row y0 + i*s + t
        out = r.new_zeros((rows_hr, cols_hr))
        # Taps q*s ... q*s + s - 1 of all samples cover consecutive rows: one add per block of s taps.
        for q in range(0, ly, s):
            out[self.y0 + q:self.y0 + q + s * rows].view(rows, s, cols_hr).add_(taps[:, q:q + s])
        return out


@numba.njit(**_JIT)
def _btv_add(x, drs, dcs, weights, eps, grad):  # pragma: no cover (compiled)
    """Bilateral-TV value, its gradient added to ``grad`` in place.

    Written as a gather, so rows run in parallel without races: each pixel sums over all its neighbours ``n``
    ``w_n * phi(x[p] - x[n])`` (phi = d/sqrt(d^2 + eps^2), odd), which is the gradient of
    ``sum over pairs w * (sqrt(d^2 + eps^2) - eps)``; the value counts each pair twice, hence the half.
    """
    rows, cols = x.shape
    eps2 = np.float32(eps * eps)
    per_row = np.zeros(rows)
    for i in numba.prange(rows):
        xi, gi = x[i], grad[i]
        value = 0.0
        for o in range(drs.size):
            near = i + drs[o]
            if near < 0 or near >= rows:
                continue
            # Slices instead of j + dc: an index that may be negative gets numba's wrap-around test, which stops
            # the vectorisation.
            j0, j1 = max(0, -dcs[o]), min(cols, cols - dcs[o])
            a, b, g = xi[j0:j1], x[near, j0 + dcs[o]:j1 + dcs[o]], gi[j0:j1]
            w = np.float32(weights[o])
            roots = np.float32(0.0)
            for j in range(j1 - j0):
                d = a[j] - b[j]
                root = math.sqrt(d * d + eps2)
                roots += root
                g[j] += w * d / root
            value += weights[o] * (roots - eps * (j1 - j0))
        per_row[i] = value
    return 0.5 * per_row.sum()


@numba.njit(**_JIT)
def _forward_cpu(x, wy, wx, y0, x0, s, rows, cols):  # pragma: no cover (compiled)
    """:meth:`_SeparableOperator.forward`, one output row of every frame per parallel task."""
    k, ly = wy.shape
    lx = wx.shape[1]
    out = np.empty((rows, k, cols), x.dtype)
    for i in numba.prange(rows):
        by_rows = np.empty(x.shape[1], x.dtype)
        for f in range(k):
            by_rows[:] = 0.0
            for t in range(ly):
                w, src = wy[f, t], x[y0 + i * s + t]
                for c in range(by_rows.size):
                    by_rows[c] += w * src[c]
            for j in range(cols):
                window = by_rows[x0 + j * s:x0 + j * s + lx]
                value = 0.0
                for u in range(lx):
                    value += wx[f, u] * window[u]
                out[i, f, j] = value
    return out


@numba.njit(**_JIT)
def _adjoint_cpu(r, wy, wx, y0, x0, s, rows_hr, cols_hr):  # pragma: no cover (compiled)
    """:meth:`_SeparableOperator.adjoint`: the column taps scattered per input row, then each output row gathers
    the ``ly / s`` input rows whose row taps reach it (no two tasks write one row)."""
    rows, k, cols = r.shape
    ly, lx = wy.shape[1], wx.shape[1]
    by_rows = np.zeros((rows, k, cols_hr), r.dtype)
    for i in numba.prange(rows):
        for f in range(k):
            for j in range(cols):
                window, value = by_rows[i, f, x0 + j * s:x0 + j * s + lx], r[i, f, j]
                for u in range(lx):
                    window[u] += wx[f, u] * value
    out = np.zeros((rows_hr, cols_hr), r.dtype)
    for row in numba.prange(rows_hr):
        t_rel, dst = row - y0, out[row]
        for i in range(max(0, (t_rel - ly) // s + 1), min(rows - 1, t_rel // s) + 1):
            for f in range(k):
                w, src = wy[f, t_rel - i * s], by_rows[i, f]
                for c in range(cols_hr):
                    dst[c] += w * src[c]
    return out


# Chunks of the flat grid per parallel task in the L-BFGS kernels: long enough to vectorise, and each task keeps
# its own partial sums.
_CHUNK = 1 << 14


@numba.njit(**_JIT)
def _step_along_cpu(mem, coef, step, direction, point):  # pragma: no cover (compiled)
    """:func:`_step_along` in one pass over the history."""
    rows, n = mem.shape
    for c in numba.prange((n + _CHUNK - 1) // _CHUNK):
        lo, hi = c * _CHUNK, min(n, (c + 1) * _CHUNK)
        d = direction[lo:hi]
        d[:] = 0.0
        for r in range(rows):
            if coef[r] != 0.0:
                w, src = coef[r], mem[r, lo:hi]
                for j in range(hi - lo):
                    d[j] += w * src[j]
        p = point[lo:hi]
        for j in range(hi - lo):
            p[j] += step * d[j]


@numba.njit(**_JIT)
def _store_pair_cpu(mem, s_row, y_row, direction, step, new_grad):  # pragma: no cover (compiled)
    """:func:`_store_pair` in one pass: the new rows written and their inner products summed per chunk."""
    rows, n = mem.shape
    n_chunks = (n + _CHUNK - 1) // _CHUNK
    partial = np.zeros((n_chunks, rows, 3))
    for c in numba.prange(n_chunks):
        lo, hi = c * _CHUNK, min(n, (c + 1) * _CHUNK)
        s, y, g = mem[s_row, lo:hi], mem[y_row, lo:hi], mem[rows - 1, lo:hi]
        for j in range(hi - lo):
            s[j] = step * direction[lo + j]
            y[j] = new_grad[lo + j] - g[j]
            g[j] = new_grad[lo + j]
        for r in range(rows):
            src = mem[r, lo:hi]
            ds, dy, dg = np.float32(0.0), np.float32(0.0), np.float32(0.0)
            for j in range(hi - lo):
                ds += src[j] * s[j]
                dy += src[j] * y[j]
                dg += src[j] * g[j]
            partial[c, r, 0], partial[c, r, 1], partial[c, r, 2] = ds, dy, dg
    return partial.sum(axis=0)

