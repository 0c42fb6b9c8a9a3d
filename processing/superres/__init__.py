"""Multi-frame super-resolution of a burst captured under machine vibration (seed 000; issue 7).

``register(frames)`` measures each frame's sub-pixel offset against frame 0; ``super_resolve(frames, scale,
method)`` fuses the burst into one image with ``scale`` times the sampling:

- ``"bicubic"``: bicubic interpolation of frame 0 alone, the single-frame reference;
- ``"classical"``: registration, shift-and-add, then the robust MAP solver with an explicit forward model and a
  bilateral-TV prior (Farsiu et al. 2004); needs no training;
- ``"network"``: the classical registration and MAP fusion at x2, refined by a small CNN trained here on simulated
  bursts of real photographs (``bench/train_superres.py``); above x2 resampled bicubically.

With N frames the sampling gain is about sqrt(N) per axis, and only where the optics pass frequencies above the
sensor's Nyquist; see docs/superres.md.
"""

from __future__ import annotations

import cv2
import numpy as np

from ._checks import check_burst, check_scale
from .classical import map_super_resolve, shift_and_add
from .forward import degrade
from .network import network_super_resolve
from .registration import RegistrationError, register

METHODS = ("bicubic", "classical", "network")

__all__ = ["METHODS", "RegistrationError", "degrade", "map_super_resolve", "network_super_resolve", "register",
           "shift_and_add", "super_resolve"]


def super_resolve(frames, scale: int, method: str = "bicubic", *, psf_sigma_px: float = 0.3,
                  max_shift_px: float | None = None, solve_scale: int | None = None) -> np.ndarray:
    """Fuse a burst into one image of ``scale`` times the sampling, in the geometry of frame 0.

    Parameters
    ----------
    frames : (K, H, W) array_like or sequence of 2-D arrays
        The burst: one shape and dtype; K >= 2 for ``"classical"`` and ``"network"``, K >= 1 for ``"bicubic"``.
    scale : int
        Output pixels per input pixel, 2 to 8 (2 and 4 are what the methods are evaluated at).
    method : {"bicubic", "classical", "network"}
        See the module docstring.
    psf_sigma_px : float
        Gaussian optical PSF sigma in input pixels, the forward model of ``"classical"`` and ``"network"``.
    max_shift_px : float, optional
        Largest inter-frame offset accepted by the registration of ``"classical"`` and ``"network"`` (default: a
        quarter of the shorter side).
    solve_scale : int, optional
        For ``"classical"``: the scale the MAP problem is solved at, resampled bicubically to ``scale``
        (:func:`map_super_resolve`; ``2`` is the fast x4 path, docs/superres.md). Default ``scale``.

    Returns
    -------
    ndarray
        (H * scale, W * scale) float32 image in the input's intensity scale.

    Raises
    ------
    ValueError
        For a bad method, scale or burst (too few frames, mixed shapes or dtypes, non-finite pixels), naming the
        argument; :class:`RegistrationError` (a ``ValueError``) when a frame cannot be registered.

    References
    ----------
    S. Farsiu et al., "Fast and robust multiframe super resolution", IEEE TIP 13(10), 2004; seed 000, section III.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    scale = check_scale(scale)
    stack = check_burst(frames, min_frames=1 if method == "bicubic" else 2)
    if method == "bicubic":
        rows, cols = stack.shape[1:]
        return cv2.resize(stack[0], (cols * scale, rows * scale), interpolation=cv2.INTER_CUBIC)
    if method == "classical":
        return map_super_resolve(stack, register(stack, max_shift_px=max_shift_px), scale, psf_sigma_px=psf_sigma_px,
                                 solve_scale=solve_scale)
    return network_super_resolve(stack, scale, psf_sigma_px=psf_sigma_px, max_shift_px=max_shift_px)
