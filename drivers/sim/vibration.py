"""Machine vibration as frame jitter: a seeded, stationary 2-D random process of image offsets in pixels.

On a machine tool the head and the part shake relative to each other, so consecutive frames are displaced by
sub-pixel to few-pixel amounts (seed 000, section IV-A and Fig. 8: SIFT matches between five frames and a reference
show sub-pixel displacements). The offset ``(dx, dy)`` at time ``t`` is a sum of many sinusoids with random phases
whose power follows a one-sided spectrum ``S(f)`` between ``f_min_hz`` and ``f_max_hz`` (the spectral
representation method of Shinozuka & Deodatis 1991), scaled so each axis has standard deviation
``rms_px / sqrt(2)`` — the radial RMS ``sqrt(E[dx^2 + dy^2])`` is ``rms_px``. The process is continuous in time,
so frames taken close together are correlated, as on a real machine.

Spectra: ``"white"`` (flat), ``"pink"`` (1/f), ``"resonance"`` (a Lorentzian peak at ``resonance_hz`` with quality
factor ``q`` over a 5 % white floor: a spindle or structural mode), or a callable ``S(f_hz) -> power``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

SPECTRA = ("white", "pink", "resonance")


@dataclass(frozen=True)
class VibrationSpectrum:
    """Shape of the vibration spectrum (its scale comes from the RMS)."""

    kind: str | Callable[[np.ndarray], np.ndarray] = "resonance"
    f_min_hz: float = 1.0
    f_max_hz: float = 500.0
    resonance_hz: float = 45.0
    q: float = 5.0

    def __post_init__(self) -> None:
        if isinstance(self.kind, str) and self.kind not in SPECTRA:
            raise ValueError(f"spectrum kind must be one of {SPECTRA} or a callable, got {self.kind!r}")
        if not 0 < self.f_min_hz < self.f_max_hz:
            raise ValueError(f"need 0 < f_min_hz < f_max_hz, got {self.f_min_hz!r}, {self.f_max_hz!r}")
        if self.resonance_hz <= 0 or self.q <= 0:
            raise ValueError(f"resonance_hz and q must be positive, got {self.resonance_hz!r}, {self.q!r}")

    def power(self, f_hz: np.ndarray) -> np.ndarray:
        f = np.asarray(f_hz, dtype=np.float64)
        if callable(self.kind):
            p = np.asarray(self.kind(f), dtype=np.float64)
            if p.shape != f.shape or np.any(p < 0) or not np.all(np.isfinite(p)):
                raise ValueError("spectrum callable must return finite non-negative power for every frequency")
            return p
        if self.kind == "white":
            return np.ones_like(f)
        if self.kind == "pink":
            return 1.0 / f
        half_width = self.resonance_hz / (2.0 * self.q)
        return 1.0 / (1.0 + ((f - self.resonance_hz) / half_width) ** 2) + 0.05


class Vibration:
    """Seeded frame jitter.

    Parameters
    ----------
    rms_px
        Radial RMS of the offset, in pixels (0 disables vibration).
    spectrum
        Spectral shape; default a 45 Hz resonance with Q = 5.
    seed
        Seed of the phases and frequencies: the same seed gives the same trajectory.
    n_components
        Sinusoids per axis; more gives a more Gaussian process.
    """

    def __init__(self, rms_px: float = 0.0, spectrum: VibrationSpectrum | None = None, *, seed: int = 0,
                 n_components: int = 256) -> None:
        if not (np.isfinite(rms_px) and rms_px >= 0):
            raise ValueError(f"rms_px must be >= 0, got {rms_px!r}")
        if n_components < 1:
            raise ValueError(f"n_components must be >= 1, got {n_components!r}")
        self.rms_px = float(rms_px)
        self.spectrum = spectrum or VibrationSpectrum()
        rng = np.random.default_rng(seed)
        lo, hi = self.spectrum.f_min_hz, self.spectrum.f_max_hz
        # Frequencies jittered inside equal bins: no common period, so the trajectory never repeats exactly.
        edges = np.linspace(lo, hi, n_components + 1)
        self._freq = edges[:-1] + rng.random((2, n_components)) * np.diff(edges)
        self._phase = rng.random((2, n_components)) * 2.0 * np.pi
        power = self.spectrum.power(self._freq)
        if not np.any(power > 0):
            raise ValueError("the vibration spectrum has no power between f_min_hz and f_max_hz")
        # A cosine of amplitude a has variance a^2/2; scale so each axis has variance rms^2 / 2.
        self._amp = np.sqrt(power / power.sum(axis=1, keepdims=True)) * self.rms_px

    def offsets_px(self, t_s: np.ndarray | float) -> np.ndarray:
        """(N, 2) offsets (dx, dy) in pixels at times ``t_s`` (seconds); a scalar time gives shape (2,)."""
        t = np.asarray(t_s, dtype=np.float64)
        scalar = t.ndim == 0
        t = np.atleast_1d(t)
        if self.rms_px == 0.0:
            out = np.zeros((t.size, 2))
        else:
            arg = 2.0 * np.pi * self._freq[:, None, :] * t[None, :, None] + self._phase[:, None, :]
            out = np.sum(self._amp[:, None, :] * np.cos(arg), axis=2).T
        return out[0] if scalar else out
