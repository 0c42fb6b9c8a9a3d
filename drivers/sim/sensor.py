"""Image sensor: photo-electrons, shot and read noise, gain, bit depth.

For a pixel of relative irradiance ``E`` (1.0 = white on axis) at illumination factor ``L`` the expected signal is
``mu = E * L * flux_e_per_us * exposure_us`` electrons, clipped at the full well. Shot noise (variance ``mu``) and
read noise (``read_noise_e``) are drawn together as one Gaussian of variance ``mu + read_noise_e^2`` — exact in
variance, and within a fraction of a count of Poisson in shape above ~10 e-. The ADC maps electrons to digital
numbers with the conversion gain ``K = (2^bits - 1) / full_well_e * 10^(gain_db / 20)`` DN/e- and rounds; so for
an unclipped pixel ``var(DN) = K * mean(DN) + (K * read_noise_e)^2 + 1/12`` (the photon transfer curve of EMVA
1288). Not modelled: dark current, fixed-pattern noise, PRNU, black-level offset.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.sim._validate import check_positive

BIT_DEPTHS = (8, 10, 12, 16)


@dataclass(frozen=True)
class SensorModel:
    """Sensor and exposure.

    Parameters
    ----------
    full_well_e
        Electrons at saturation; at 0 dB gain a full well is the top digital number.
    read_noise_e
        RMS read noise in electrons.
    bit_depth
        ADC bits: 8 (uint8 frames), 10, 12 or 16 (uint16 frames, values not rescaled).
    exposure_us
        Exposure time.
    gain_db
        Analogue gain, 20 log10 of the factor on the conversion gain.
    flux_e_per_us
        Electrons per microsecond collected by a white pixel at illumination factor 1. The default puts a white
        pixel at 80 % of the full well for 2 ms.
    """

    full_well_e: float = 10000.0
    read_noise_e: float = 3.0
    bit_depth: int = 8
    exposure_us: float = 2000.0
    gain_db: float = 0.0
    flux_e_per_us: float = 4.0

    def __post_init__(self) -> None:
        for name in ("full_well_e", "exposure_us", "flux_e_per_us"):
            check_positive(name, getattr(self, name))
        if not (np.isfinite(self.read_noise_e) and self.read_noise_e >= 0):
            raise ValueError(f"read_noise_e must be >= 0, got {self.read_noise_e!r}")
        if self.bit_depth not in BIT_DEPTHS:
            raise ValueError(f"bit_depth must be one of {BIT_DEPTHS}, got {self.bit_depth!r}")
        if not (np.isfinite(self.gain_db) and 0 <= self.gain_db <= 48):
            raise ValueError(f"gain_db must be in [0, 48], got {self.gain_db!r}")

    @property
    def max_dn(self) -> int:
        return 2**self.bit_depth - 1

    @property
    def dtype(self) -> type:
        return np.uint8 if self.bit_depth == 8 else np.uint16

    @property
    def conversion_gain_dn_per_e(self) -> float:
        return self.max_dn / self.full_well_e * 10.0 ** (self.gain_db / 20.0)

    def expected_electrons(self, irradiance: np.ndarray, illumination: float = 1.0) -> np.ndarray:
        """Mean signal in electrons (float32), before noise, clipped at the full well."""
        if not (np.isfinite(illumination) and illumination >= 0):
            raise ValueError(f"illumination must be >= 0, got {illumination!r}")
        scale = np.float32(illumination * self.flux_e_per_us * self.exposure_us)
        mu = np.multiply(irradiance, scale, dtype=np.float32)
        return np.clip(mu, 0.0, self.full_well_e, out=mu)

    def expose(self, irradiance: np.ndarray, rng: np.random.Generator, illumination: float = 1.0) -> np.ndarray:
        """Digitised frame (uint8 or uint16) of a relative irradiance map, with noise drawn from ``rng``."""
        mu = self.expected_electrons(irradiance, illumination)
        noise = rng.standard_normal(mu.shape, dtype=np.float32)
        std = np.sqrt(mu + np.float32(self.read_noise_e**2))
        electrons = mu + noise * std
        # The well clips the collected charge; the ADC clips and rounds what the gain makes of it.
        np.clip(electrons, 0.0, self.full_well_e, out=electrons)
        dn = electrons * np.float32(self.conversion_gain_dn_per_e)
        np.rint(dn, out=dn)
        np.clip(dn, 0, self.max_dn, out=dn)
        return dn.astype(self.dtype)
