"""Image filters the simulator renders with: wide Gaussian blurs through a pyramid, exact sub-pixel shifts."""

from __future__ import annotations

import os

import cv2
import numpy as np
from scipy import fft

# Beyond this sigma (px) a blur runs on a 2^k-times reduced image; below it directly.
_DIRECT_SIGMA_PX = 2.5
_WORKERS = min(4, os.cpu_count() or 1)


def gaussian_blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur of a float32 image, through a 2^k pyramid when ``sigma_px`` is wide.

    Downsampling by ``f`` (area average) and upsampling (bilinear) add a variance of about ``f^2 / 4`` px^2, which
    is taken off the blur done at the reduced size. The image is padded to a multiple of ``f`` so the reduced grid
    stays aligned with the full one.
    """
    if sigma_px <= _DIRECT_SIGMA_PX:
        return cv2.GaussianBlur(image, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT101)
    f = 2 ** int(np.floor(np.log2(sigma_px / 1.25)))
    h, w = image.shape
    pad_y, pad_x = (-h) % f, (-w) % f
    padded = cv2.copyMakeBorder(image, 0, pad_y, 0, pad_x, cv2.BORDER_REFLECT101) if pad_x or pad_y else image
    hp, wp = padded.shape
    small = cv2.resize(padded, (wp // f, hp // f), interpolation=cv2.INTER_AREA)
    residual = np.sqrt(max((sigma_px / f) ** 2 - 0.25, 0.25))
    small = cv2.GaussianBlur(small, (0, 0), residual, borderType=cv2.BORDER_REFLECT101)
    big = cv2.resize(small, (wp, hp), interpolation=cv2.INTER_LINEAR)
    return big[:h, :w]


def shift_image(image: np.ndarray, dx_px: float, dy_px: float) -> np.ndarray:
    """Move an image's content by (+dx, +dy) pixels, exactly for band-limited content (a Fourier phase ramp).

    Interpolating kernels (bicubic, Lanczos) bend the phase near Nyquist, which sub-pixel registration and
    multi-frame super-resolution notice; the rendered images are band-limited by the diffraction floor, so the
    Fourier shift is the honest one. The image is reflection-padded first, so what enters at a border is the mirror
    of what was there, not the opposite border.
    """
    if dx_px == 0.0 and dy_px == 0.0:
        return image
    h, w = image.shape
    m = int(np.ceil(max(abs(dx_px), abs(dy_px)))) + 8
    big_h, big_w = fft.next_fast_len(h + 2 * m, real=True), fft.next_fast_len(w + 2 * m, real=True)
    padded = cv2.copyMakeBorder(image.astype(np.float32, copy=False), m, big_h - h - m, m, big_w - w - m,
                                cv2.BORDER_REFLECT101)
    spectrum = fft.rfft2(padded, workers=_WORKERS)
    spectrum *= np.exp(-2j * np.pi * fft.fftfreq(big_h) * dy_px).astype(np.complex64)[:, None]
    spectrum *= np.exp(-2j * np.pi * fft.rfftfreq(big_w) * dx_px).astype(np.complex64)[None, :]
    return fft.irfft2(spectrum, s=(big_h, big_w), workers=_WORKERS)[m:m + h, m:m + w]
