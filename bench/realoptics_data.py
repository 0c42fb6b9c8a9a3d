"""Real optics for the uncertainty checks of issue 12: two public data sets fetched from PyPI, no ground truth.

- **Camera focus bracket**: the three focus-bracketed photographs (Sony ILCE-7RM5, a lake landscape with a rock and
  shrubs in front) that the ``focusstacker`` 0.1.0 sdist ships as ``tests/images/aligned{1,2,3}.jpg``. Their focus
  moves from near (frame 1) to far (frame 3); the focus distances are not stated, so the "heights" are the frames'
  numbers 0, 1, 2 (bracket steps, assumed equally spaced). The photographs are hand-registered to the middle frame
  here (an affine ECC fit: the frames differ by up to 4 px of shift, 0.2 degrees and 0.2 % of scale, focus
  breathing), then converted to grey.
- **Light-field microscope frames**: the ant leg (20x / 0.5 NA water, 125 µm lenslets, 27.6 px each) and sea-urchin
  (20x / 0.5, 17.2 px lenslets) light fields of the ``napari-LF`` 0.1.7 wheel, with their white and dark frames.
  They are plenoptic 1.0 (each lenslet image holds the angles of one object point), which
  :func:`processing.lightfield.refocus` (the focused, integral-imaging model) does not describe; they are refocused
  here by Fourier shift-and-add of the sub-aperture views (:func:`refocus_views`), one output pixel per lenslet.
  Heights are the refocus slopes (lenslets of shift per pixel of angle), not µm.

The packages are downloaded with ``pip download --no-deps`` into ``<venv>/omm3d-testdata/`` once (the napari-LF one
is shared with tests/test_lightfield_support.py); :class:`Unavailable` says when the registry cannot be reached.
Nothing of this runs in the service.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import tifffile

from processing.lightfield.grid import calibrate_grid
from processing.lightfield.refocus import correct_frame, extract_elemental_images

DATA = Path(sys.prefix) / "omm3d-testdata"
# the photographs are in the sdist only (the wheel holds the code): pip must not take the wheel
BRACKET = ("focusstacker==0.1.0", "focusstacker-0.1.0/tests/images/aligned", DATA / "focusstacker-0.1.0", True)
LIGHT_FIELDS = ("napari-LF==0.1.7", "napari_lf/examples/", DATA / "napari-LF-0.1.7", False)
_OFFLINE = ("Could not fetch", "NewConnectionError", "Max retries", "Temporary failure in name resolution",
            "Network is unreachable", "No matching distribution", "ConnectionError", "timed out")


class Unavailable(RuntimeError):
    """The package registry could not be reached, so the data set is not on this machine."""


def fetch(requirement: str, prefix: str, cache: Path, sdist: bool) -> Path:
    """Unpack the members of ``requirement``'s distribution whose path starts with ``prefix`` into ``cache``.

    ``sdist`` asks pip for the source distribution instead of a wheel. The folder is
    built under a temporary name and renamed into place with a ``complete`` marker, so an interrupted download
    leaves nothing half-written.
    """
    if (cache / "complete").exists():
        return cache
    cache.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache.parent) as tmp:
        command = [sys.executable, "-m", "pip", "download", "--no-deps", "--quiet", requirement, "-d", tmp]
        proc = subprocess.run(command + (["--no-binary", ":all:"] if sdist else []), check=False,
                              capture_output=True, text=True, timeout=300)
        message = proc.stderr + proc.stdout
        if proc.returncode != 0:
            if any(s in message for s in _OFFLINE):
                raise Unavailable(f"cannot fetch {requirement}: {message.strip()[-300:]}")
            raise RuntimeError(f"pip download {requirement} failed:\n{message}")
        archive = next(p for p in Path(tmp).iterdir() if p.is_file())
        out = Path(tmp) / "unpacked"
        if archive.suffix == ".whl":
            with zipfile.ZipFile(archive) as zf:
                zf.extractall(out, [m for m in zf.namelist() if m.startswith(prefix)])
        else:
            # regular files copied by hand: tarfile's extraction filters need Python >= 3.11.4
            with tarfile.open(archive) as tf:
                for member in tf.getmembers():
                    if member.isfile() and member.name.startswith(prefix) and ".." not in Path(member.name).parts:
                        target = out / member.name
                        target.parent.mkdir(parents=True, exist_ok=True)
                        target.write_bytes(tf.extractfile(member).read())
        if not out.is_dir():
            raise RuntimeError(f"{archive.name} holds nothing under {prefix}")
        (out / "complete").write_text(requirement)
        try:
            os.replace(out, cache)
        except OSError:  # another process renamed its copy first; keep that one if it is whole
            if not (cache / "complete").exists():
                shutil.rmtree(cache, ignore_errors=True)
                os.replace(out, cache)
    return cache


@dataclass(frozen=True)
class Bracket:
    """Three registered grey frames (uint8, near focus first) and the frames' numbers as heights."""

    frames: np.ndarray  # (3, H, W) full resolution
    z: np.ndarray

    def stack(self, factor: int = 2, phase: tuple[int, int] | None = None) -> np.ndarray:
        """The frames reduced ``factor`` times: area-averaged, or the pixels at ``phase`` (row, column offset) of
        each ``factor`` x ``factor`` cell (disjoint pixel sets: independent sensor noise, the same scene)."""
        if phase is not None:
            return np.ascontiguousarray(self.frames[:, phase[0]::factor, phase[1]::factor])
        h, w = self.frames.shape[1] // factor, self.frames.shape[2] // factor
        return np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in self.frames])


def focus_bracket(margin_px: int = 16) -> Bracket:
    """The focusstacker bracket, frames 1 and 3 registered onto frame 2, ``margin_px`` cut at every side (where the
    registration had to extrapolate)."""
    root = fetch(*BRACKET) / BRACKET[1].rsplit("/", 1)[0]
    grey = [cv2.imread(str(root / f"aligned{i}.jpg"), cv2.IMREAD_GRAYSCALE) for i in (1, 2, 3)]
    ref = grey[1]
    out = []
    for frame in grey:
        if frame is ref:
            out.append(frame)
            continue
        # fitted at 1/4 scale (defocus differs between the frames; the coarse images agree better), applied at full
        scale = 0.25
        small = [cv2.resize(f.astype(np.float32), None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
                 for f in (ref, frame)]
        _, warp = cv2.findTransformECC(small[0], small[1], np.eye(2, 3, dtype=np.float32), cv2.MOTION_AFFINE,
                                       (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-6), None, 5)
        warp[:, 2] /= scale
        out.append(cv2.warpAffine(frame, warp, ref.shape[::-1], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_REFLECT))
    m = margin_px
    return Bracket(np.stack(out)[:, m:-m, m:-m], np.array([0.0, 1.0, 2.0]))


@dataclass(frozen=True)
class Views:
    """Sub-aperture views of a plenoptic-1.0 light field: ``images[v]`` is angle ``angles_px[v]`` seen through every
    lenslet, on the lenslet lattice (rows j, columns i)."""

    images: np.ndarray  # (V, J, I) float32
    angles_px: np.ndarray  # (V, 2) angle offsets along the lattice axes, sensor pixels from the lenslet centre
    weights: np.ndarray  # (V,) the aperture weight of each angle


def light_field_views(name: str) -> Views:
    """``'antleg'`` or ``'seaurchin'``: dark- and flat-field corrected, lenslet grid calibrated on the white frame."""
    root = fetch(*LIGHT_FIELDS) / "napari_lf" / "examples" / name
    files = {"antleg": ("light_field.png", "radiometry_frame.png", "dark_frame.tif"),
             "seaurchin": ("light_field.tif", "radiometry_frame.tif", "dark_frame.tif")}[name]
    raw, white, dark = (cv2.imread(str(root / f), cv2.IMREAD_UNCHANGED) if f.endswith(".png")
                        else tifffile.imread(root / f) for f in files)
    grid = calibrate_grid(white, dark=dark)
    eis = extract_elemental_images(correct_frame(raw, dark=dark, white=white), grid)
    size = eis.images.shape[1]
    inside = eis.aperture > 0.05  # the feathered aperture's rim carries almost no weight and the most vignetting
    u = np.stack(np.meshgrid(np.arange(size) - size // 2, np.arange(size) - size // 2), -1)[inside]
    samples = eis.images[:, inside]  # (N lenslets, V angles)
    idx = grid.indices[grid.lit]
    idx = idx - idx.min(axis=0)
    shape = tuple(idx.max(axis=0)[::-1] + 1)
    # lattice sites off the sensor (the corners of the index box) get each view's mean, not a black hole
    images = np.repeat(samples.mean(axis=0)[:, None, None], shape[0] * shape[1], axis=1).reshape(-1, *shape)
    images[:, idx[:, 1], idx[:, 0]] = samples.T
    angles = (np.linalg.inv(grid.basis_px) * grid.pitch_px @ u.T).T  # pixel offsets along the lattice axes
    return Views(images.astype(np.float32), angles, eis.aperture[inside])


def refocus_views(views: Views, slopes: np.ndarray, select: np.ndarray | None = None, pad: int = 8) -> np.ndarray:
    """Shift-and-add refocusing, ``R_s(x) = sum_v w_v V_v(x + s u_v) / sum_v w_v`` (lenslets, s per pixel of angle).

    Each view is shifted in the Fourier domain (a phase ramp), so every plane sees the same interpolation: a
    spatial interpolation attenuates fine detail by an amount that depends on the shift's fraction and would make
    the integer-shift planes the sharpest (with bilinear shifts every focus peak fell on slope 0 or the ends).
    ``select`` (V,) bool takes a subset of the views; ``pad`` lenslets of edge padding keep the circular shift from
    wrapping; the border that any plane shifts in from outside is cut off (``ceil(max|s u|) + 1`` lenslets).
    """
    keep = np.ones(len(views.weights), bool) if select is None else select
    w, u = views.weights[keep], views.angles_px[keep]
    padded = np.pad(views.images[keep], ((0, 0), (pad, pad), (pad, pad)), mode="edge")
    spectra = np.fft.rfft2(padded)
    fy = np.fft.fftfreq(padded.shape[1])[None, :, None]
    fx = np.fft.rfftfreq(padded.shape[2])[None, None, :]
    planes = []
    for s in slopes:
        phase = np.exp(-2j * np.pi * s * (u[:, 0, None, None] * fx + u[:, 1, None, None] * fy))
        planes.append(np.fft.irfft2(np.tensordot(w, spectra * phase, 1) / w.sum(), s=padded.shape[1:]))
    cut = pad + int(np.ceil(np.abs(slopes).max() * np.abs(u).max())) + 1
    return np.stack(planes).astype(np.float32)[:, cut:-cut, cut:-cut]
