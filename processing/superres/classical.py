"""Classical multi-frame super-resolution: shift-and-add, then a robust MAP estimate (Farsiu et al. 2004)."""

from __future__ import annotations

import cv2
import numpy as np
import torch
from scipy.fft import next_fast_len

from ._checks import check_burst, check_scale, check_shifts, resolve_device
from .forward import fold_decimate, fold_margin_px, transfer_function

# Charbonnier smoothing of |.|: a differentiable L1 that L-BFGS can minimise; far below the noise of 8-bit frames.
_EPS = 1e-3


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


def _shift_and_add(stack: np.ndarray, shifts: np.ndarray, scale: int) -> np.ndarray:
    k, rows, cols = stack.shape
    out_rows, out_cols = rows * scale, cols * scale
    acc = np.zeros(out_rows * out_cols)
    count = np.zeros(out_rows * out_cols)
    i = np.arange(rows)[:, None]
    j = np.arange(cols)[None, :]
    for frame, (dx, dy) in zip(stack, shifts):
        # Pixel (i, j) of this frame saw the scene at input coordinate (i - dy, j - dx); pixel centres of the
        # output grid sit at (n + 0.5) / scale - 0.5 input pixels.
        # (round half up: at even scales input pixel centres fall exactly between output pixels.)
        r = np.floor(scale * (i - dy + 0.5)).astype(int)
        c = np.floor(scale * (j - dx + 0.5)).astype(int)
        ok = (r >= 0) & (r < out_rows) & (c >= 0) & (c < out_cols)
        flat = np.broadcast_to(r * out_cols + c, frame.shape)[ok]
        acc += np.bincount(flat, frame[ok], minlength=acc.size)
        count += np.bincount(flat, minlength=count.size)
    fill = cv2.resize(stack[0], (out_cols, out_rows), interpolation=cv2.INTER_CUBIC).ravel()
    out = np.where(count > 0, acc / np.maximum(count, 1), fill)
    return out.reshape(out_rows, out_cols).astype(np.float32)


def map_super_resolve(frames, shifts_px, scale: int, *, psf_sigma_px: float = 0.3, data_norm: str = "l1",
                      lambda_btv: float = 0.05, alpha: float = 0.7, btv_radius: int = 2, n_iter: int = 20,
                      device: str | torch.device | None = None) -> np.ndarray:
    """Robust maximum-a-posteriori super-resolution with an explicit forward model and bilateral TV prior.

    Minimises over the output image ``x``::

        sum_k || M (D B S_k x - y_k) ||_p  +  lambda_btv * sum_{l,m} alpha^(|l|+|m|) || x - S_x^l S_y^m x ||_1

    (Farsiu et al. 2004, eq. 22) where ``S_k`` shifts by frame ``k``'s offset, ``B`` is the Gaussian PSF and the
    pixel's area integration, ``D`` decimates (:mod:`processing.superres.forward`) and ``M`` masks a margin the
    frames never saw, so the periodic Fourier operator wraps only into unobserved pixels. ``|.|`` is made
    differentiable (Charbonnier, eps = 1e-3 of the intensity range) and minimised by L-BFGS, started from
    :func:`shift_and_add`. One frame is allowed: it is the single-frame baseline of the same solver.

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
    dev = resolve_device(device)

    lo, hi = float(stack.min()), float(stack.max())
    span = hi - lo if hi > lo else 1.0
    y = (stack - lo) / span
    k, rows, cols = y.shape
    m = fold_margin_px(float(np.abs(shifts).max()), psf_sigma_px)
    prow, pcol = next_fast_len(rows + 2 * m), next_fast_len(cols + 2 * m)
    y_pad = np.zeros((k, prow, pcol), np.float32)
    y_pad[:, m:m + rows, m:m + cols] = y
    mask = np.zeros((prow, pcol), np.float32)
    mask[m:m + rows, m:m + cols] = 1.0
    x0 = _shift_and_add(y, shifts, scale)
    x0 = np.pad(x0, ((m * scale, (prow - rows - m) * scale), (m * scale, (pcol - cols - m) * scale)), mode="edge")

    y_t = torch.from_numpy(y_pad).to(dev)
    mask_t = torch.from_numpy(mask).to(dev)
    h_t = transfer_function((prow * scale, pcol * scale), scale, torch.from_numpy(shifts).to(dev), psf_sigma_px)
    x = torch.from_numpy(x0).to(dev)
    offsets = [(dr, dc) for dr in range(0, btv_radius + 1) for dc in range(-btv_radius, btv_radius + 1)
               if dr > 0 or dc > 0]
    n_obs = float(k * rows * cols)
    n_out = float(x.numel())

    def robust_and_slope(r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Charbonnier value summed, and its derivative (written over ``r``)."""
        root = torch.sqrt(r * r + _EPS**2)
        value = (root - _EPS).sum()
        return value, r.div_(root)

    # Value and gradient by hand, frame by frame: autograd would keep (K, rows, cols) complex temporaries of the
    # output grid alive, several times the memory and twice the time at x4.
    def objective(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        spectrum = torch.fft.fft2(x)
        back = torch.zeros_like(spectrum)
        data = x.new_zeros(())
        for j in range(k):
            r = (torch.fft.ifft2(fold_decimate(spectrum * h_t[j], scale)).real - y_t[j]) * mask_t
            if data_norm == "l1":
                value, slope = robust_and_slope(r)
            else:
                value, slope = 0.5 * (r * r).sum() / _EPS, r / _EPS
            data = data + value
            # Adjoint: LR spectrum tiled over the folded bands, times the conjugate transfer (norms cancel).
            back += torch.fft.fft2(slope * mask_t).repeat(scale, scale) * h_t[j].conj()
        grad = torch.fft.ifft2(back).real / n_obs
        prior = x.new_zeros(())
        for dr, dc in offsets:
            w = lambda_btv * alpha ** (abs(dr) + abs(dc)) / n_out
            value, slope = robust_and_slope(x - torch.roll(x, (dr, dc), (0, 1)))
            prior = prior + w * value
            grad += w * (slope - torch.roll(slope, (-dr, -dc), (0, 1)))
        return data / n_obs + prior, grad

    if n_iter:
        x.requires_grad_(True)
        opt = torch.optim.LBFGS([x], lr=1.0, max_iter=n_iter, history_size=10, line_search_fn="strong_wolfe",
                                tolerance_grad=1e-9, tolerance_change=1e-12)

        def closure() -> torch.Tensor:
            with torch.no_grad():
                loss, x.grad = objective(x)
            return loss

        opt.step(closure)
    r0, c0 = m * scale, m * scale
    out = x.detach()[r0:r0 + rows * scale, c0:c0 + cols * scale].cpu().numpy()
    return (out * span + lo).astype(np.float32)
