"""The imaging model of a burst: shift, optical PSF, pixel integration, decimation.

One low-resolution frame ``k`` of a high-resolution scene ``x`` (Farsiu et al. 2004, eq. 1)::

    y_k = D B S_k x + n_k

``S_k`` translates the scene by the frame's offset ``(dx_k, dy_k)`` (input pixels; the content of frame ``k`` is
displaced by ``+d_k`` against frame 0), ``B`` is the optical PSF (Gaussian, ``psf_sigma_px`` in input pixels)
followed by the pixel's integration over its area (a box one input pixel wide, 100 % fill factor) and ``D`` keeps
one sample per input pixel. Input pixel ``i`` covers output pixels ``i*scale ... i*scale + scale - 1``, so a frame
with no offset is the area average (``cv2.INTER_AREA``) of the blurred scene, and the pixel-centre convention is
the one of ``cv2.resize``.

All of ``S_k`` and ``B`` are applied as one transfer function in the Fourier domain, so sub-pixel shifts are exact
for a band-limited scene; the scene is treated as periodic, so callers keep a margin (see ``fold_margin_px``).
The same operator generates the training bursts of the network; its per-axis spatial kernels
(``axis_kernels``, the inverse transform of the same transfer) are the data term of the classical solver.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def _axis_transfer(n: int, scale: int, shifts_px: torch.Tensor, psf_sigma_px: float) -> torch.Tensor:
    """(K, n) complex128 transfer of ``B S_k`` along one axis of ``n`` high-resolution pixels."""
    dev = shifts_px.device
    sigma = psf_sigma_px * scale
    f = torch.fft.fftfreq(n, dtype=torch.float64, device=dev)  # cycles per output pixel
    otf = torch.exp(-2.0 * math.pi**2 * sigma**2 * f**2)
    # mean of x[n .. n+scale-1]: the pixel integrates the output pixels it covers, anchored at its corner.
    m = torch.arange(scale, dtype=torch.float64, device=dev)[:, None]
    box = torch.exp(2j * math.pi * f[None] * m).mean(0)
    phase = torch.exp(-2j * math.pi * f[None] * shifts_px.to(torch.float64)[:, None] * scale)
    return (otf * box)[None] * phase


def transfer_function(shape_hr: tuple[int, int], scale: int, shifts_px: torch.Tensor, psf_sigma_px: float,
                      ) -> torch.Tensor:
    """Fourier transfer of ``B S_k`` on the high-resolution grid, one per frame.

    Parameters
    ----------
    shape_hr : tuple of int
        (rows, cols) of the high-resolution grid.
    scale : int
        Output pixels per input pixel along each axis.
    shifts_px : torch.Tensor
        (K, 2) offsets (dx, dy) in input pixels; dtype float64 recommended.
    psf_sigma_px : float
        Standard deviation of the Gaussian optical PSF in input pixels (0: ideal optics).

    Returns
    -------
    torch.Tensor
        (K, rows, cols) complex64 transfer functions for ``torch.fft.fft2`` spectra.
    """
    rows, cols = shape_hr
    # Gaussian, box and phase ramp are separable, so the 2-D transfer is an outer product (building it directly
    # in 2-D costs more than the solver's iterations at x4).
    ty = _axis_transfer(rows, scale, shifts_px[:, 1], psf_sigma_px).to(torch.complex64)
    tx = _axis_transfer(cols, scale, shifts_px[:, 0], psf_sigma_px).to(torch.complex64)
    return ty[:, :, None] * tx[:, None, :]


def axis_kernels(scale: int, shifts_px, psf_sigma_px: float, rel_tol: float = 1e-3) -> tuple[int, np.ndarray]:
    """The operator ``D B S_k`` along one axis as short spatial kernels: ``y_k[i] = sum_t w[k, t] x[i*scale + t0 + t]``.

    The kernels are the inverse transform of the same 1-D transfer as :func:`transfer_function` (on a period long
    enough to be aperiodic), cut to the taps above ``rel_tol`` of the largest. With a PSF the kernel decays fast
    (x4, sigma 0.3 px: 11-12 taps per frame, <= 2e-4 of its L1 mass left out); without one a sub-pixel shift is a
    band-limited (sinc-like) interpolation whose tails are cut at ~1e-2 of the mass.

    Parameters
    ----------
    scale : int
        Output pixels per input pixel.
    shifts_px : array_like
        (K,) offsets of the frames along this axis, input pixels.
    psf_sigma_px : float
        Gaussian PSF sigma in input pixels.
    rel_tol : float
        Taps below this fraction of the largest one are dropped (from both ends).

    Returns
    -------
    t0 : int
        High-resolution offset of the first tap relative to ``i * scale``.
    weights : ndarray
        (K, L) float32 taps, one row per frame, on the common support of all frames.
    """
    shifts = torch.as_tensor(np.asarray(shifts_px, dtype=np.float64)).reshape(-1)
    half = scale * (int(np.ceil(np.abs(shifts.numpy()).max(initial=0.0) + 6 * psf_sigma_px)) + 64)
    g = torch.fft.ifft(_axis_transfer(2 * half, scale, shifts, psf_sigma_px), dim=-1).real.numpy()
    # The circular convolution sums x[n - m] g[m]: tap t (x[i*scale + t]) has weight g[-t].
    t = np.arange(-half + 1, half)
    w = g[:, (-t) % (2 * half)]
    keep = np.flatnonzero(np.abs(w).max(axis=0) >= rel_tol * np.abs(w).max())
    return int(t[keep[0]]), np.ascontiguousarray(w[:, keep[0]:keep[-1] + 1], dtype=np.float32)


def fold_decimate(spectrum_hr: torch.Tensor, scale: int) -> torch.Tensor:
    """Spectrum of ``x[..., ::scale, ::scale]`` from the spectrum of ``x`` (aliasing folds the bands onto each other).

    Parameters
    ----------
    spectrum_hr : torch.Tensor
        (..., rows, cols) ``fft2`` spectrum, rows and cols multiples of ``scale``.
    scale : int
        Decimation factor.

    Returns
    -------
    torch.Tensor
        (..., rows // scale, cols // scale) spectrum of the decimated signal.
    """
    *lead, rows, cols = spectrum_hr.shape
    folded = spectrum_hr.reshape(*lead, scale, rows // scale, scale, cols // scale)
    return folded.sum(dim=(-4, -2)) / scale**2


def degrade(hr: np.ndarray | torch.Tensor, shifts_px, scale: int, psf_sigma_px: float = 0.3,
            margin_px: int | None = None) -> np.ndarray | torch.Tensor:
    """Noise-free burst of a high-resolution scene through the forward model.

    Parameters
    ----------
    hr : ndarray or torch.Tensor
        (rows, cols) scene on the output grid, rows and cols multiples of ``scale``.
    shifts_px : array_like
        (K, 2) offsets (dx, dy) of each frame in input (low-resolution) pixels.
    scale : int
        Output pixels per input pixel (2 or 4 in practice).
    psf_sigma_px : float
        Gaussian PSF sigma in input pixels.
    margin_px : int, optional
        Input pixels cropped from every side of the result, so that the periodic wrap-around of the Fourier
        operator never reaches the returned frames. Default: ``ceil(max |shift| + 3 sigma) + 2``.

    Returns
    -------
    ndarray or torch.Tensor
        (K, rows // scale - 2 margin, cols // scale - 2 margin) float32 frames, same type as ``hr``.

    References
    ----------
    S. Farsiu, M. D. Robinson, M. Elad, P. Milanfar, "Fast and robust multiframe super resolution", IEEE Trans.
    Image Process. 13(10), 2004, eq. (1)-(2).
    """
    as_numpy = not isinstance(hr, torch.Tensor)
    x = torch.as_tensor(np.asarray(hr, dtype=np.float32)) if as_numpy else hr.to(torch.float32)
    if x.ndim != 2:
        raise ValueError(f"hr must be a 2-D image, got shape {tuple(x.shape)}")
    if not isinstance(scale, (int, np.integer)) or scale < 1:
        raise ValueError(f"scale must be a positive integer, got {scale!r}")
    if x.shape[0] % scale or x.shape[1] % scale:
        raise ValueError(f"hr shape {tuple(x.shape)} must be a multiple of scale={scale}")
    if not (math.isfinite(psf_sigma_px) and psf_sigma_px >= 0):
        raise ValueError(f"psf_sigma_px must be >= 0, got {psf_sigma_px!r}")
    shifts = torch.as_tensor(np.asarray(shifts_px, dtype=np.float64), device=x.device)
    if shifts.ndim != 2 or shifts.shape[1] != 2:
        raise ValueError(f"shifts_px must have shape (K, 2), got {tuple(shifts.shape)}")
    if margin_px is None:
        margin_px = fold_margin_px(float(shifts.abs().max()) if shifts.numel() else 0.0, psf_sigma_px)
    h = transfer_function(tuple(x.shape), int(scale), shifts, psf_sigma_px)
    lr = torch.fft.ifft2(fold_decimate(torch.fft.fft2(x)[None] * h, int(scale))).real
    rows, cols = lr.shape[-2:]
    if 2 * margin_px >= min(rows, cols):
        raise ValueError(f"margin_px={margin_px} leaves no frame of {rows}x{cols} input pixels")
    lr = lr[:, margin_px:rows - margin_px, margin_px:cols - margin_px].contiguous()
    return lr.numpy() if as_numpy else lr


def fold_margin_px(max_shift_px: float, psf_sigma_px: float) -> int:
    """Input pixels a frame must stay away from the edge of a periodic scene: shift + PSF support + one pixel."""
    return int(math.ceil(max_shift_px + 3.0 * psf_sigma_px)) + 2
