"""Simulated bursts for training and evaluating super-resolution (bench/train_superres.py, bench/bench_superres.py).

High-resolution sources are photographs and textures that ship inside installed wheels (scikit-image's, plus
matplotlib's sample data: a portrait and a terrain height map; nothing is downloaded) and the simulator's
procedural texture; a burst is made by the forward model of ``processing.superres.forward``
(shift, PSF, pixel integration, decimation) and exposed by the simulator's sensor (shot + read noise, 8 bit).
Held-out images are never used for training.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.sim.sensor import SensorModel  # noqa: E402
from drivers.sim.surfaces import procedural_texture  # noqa: E402
from processing.superres.forward import degrade  # noqa: E402

TRAIN_IMAGES = ("astronaut", "coffee", "chelsea", "rocket", "coins", "grass", "gravel", "text", "page", "clock",
                "immunohistochemistry", "hubble_deep_field", "retina", "cell", "microaneurysms", "logo",
                "checkerboard", "shepp_logan_phantom", "motorcycle", "grace_hopper", "jacksboro_dem")
HELDOUT_IMAGES = ("camera", "moon", "brick")
TRAIN_TEXTURE_SEEDS = tuple(range(8))
HELDOUT_TEXTURE_SEEDS = (1000,)


def _wheel_image(name: str) -> np.ndarray:
    """A bundled image by name: scikit-image's ``skimage.data`` or one of the few others installed wheels ship."""
    import skimage.data

    if name == "motorcycle":  # the left view of the stereo pair (the right one is nearly the same picture)
        return skimage.data.stereo_motorcycle()[0]
    if name not in ("grace_hopper", "jacksboro_dem"):
        return np.asarray(getattr(skimage.data, name)())
    from matplotlib import cbook  # matplotlib's sample data: only the training uses these two (surfalize needs it)

    if name == "grace_hopper":
        return cv2.cvtColor(cv2.imread(cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)), cv2.COLOR_BGR2RGB)
    # jacksboro_dem: a terrain height map (USGS), the nearest thing to a measured surface that a wheel ships
    return cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"]


def load_gray(name: str) -> np.ndarray:
    """A bundled image (``skimage.data`` or another installed wheel's) as float32 grayscale in [0, 1]."""
    im = _wheel_image(name)
    if im.ndim == 3:
        im = cv2.cvtColor(im[..., :3].astype(np.uint8), cv2.COLOR_RGB2GRAY)
    im = im.astype(np.float32)
    return (im - im.min()) / max(float(im.max() - im.min()), 1e-6)


def texture(seed: int, size: int = 512) -> np.ndarray:
    """The simulator's procedural surface texture at a seeded feature scale (1.5 to 6 px)."""
    scale_px = 1.5 + 4.5 * np.random.default_rng(seed).random()
    return procedural_texture((size, size), 1.0, scale_um=scale_px, seed=seed)


def sources(heldout: bool) -> list[tuple[str, np.ndarray]]:
    names, seeds = (HELDOUT_IMAGES, HELDOUT_TEXTURE_SEEDS) if heldout else (TRAIN_IMAGES, TRAIN_TEXTURE_SEEDS)
    return [(n, load_gray(n)) for n in names] + [(f"texture{s}", texture(s)) for s in seeds]


def expose_burst(lr: np.ndarray, rng: np.random.Generator, sensor: SensorModel | None = None,
                 illumination: float = 1.0) -> np.ndarray:
    """Frames of relative irradiance through the simulator's sensor, returned as float32 irradiance again."""
    sensor = sensor or SensorModel()
    dn = np.stack([sensor.expose(f, rng, illumination) for f in lr]).astype(np.float32)
    return dn / np.float32(sensor.conversion_gain_dn_per_e * sensor.flux_e_per_us * sensor.exposure_us * illumination)


def make_burst(hr: np.ndarray, shifts_px: np.ndarray, scale: int, psf_sigma_px: float, rng: np.random.Generator,
               illumination: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(frames, ground truth): a noisy burst of ``hr`` and the part of ``hr`` the frames cover."""
    m = int(np.ceil(np.abs(shifts_px).max() + 3 * psf_sigma_px)) + 2
    lr = degrade(hr, shifts_px, scale, psf_sigma_px, margin_px=m)
    return expose_burst(lr, rng, illumination=illumination), hr[m * scale:hr.shape[0] - m * scale,
                                                               m * scale:hr.shape[1] - m * scale]
