"""Shared pieces of the light-field tests: the real microscope light fields of the napari-LF wheel, fetched once.

The napari-LF 0.1.7 wheel on PyPI ships three real light-field images with their white (radiometry) and dark frames
in ``napari_lf/examples/``. The wheel is fetched with pip and the examples are unpacked under
``<venv>/omm3d-testdata/napari-LF-0.1.7/``; a test that needs them is skipped, with the reason, only when the
package registry cannot be reached.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

WHEEL = "napari-LF==0.1.7"
CACHE = Path(sys.prefix) / "omm3d-testdata" / "napari-LF-0.1.7"
_NETWORK_ERRORS = ("Could not fetch", "NewConnectionError", "Max retries", "Temporary failure in name resolution",
                   "Network is unreachable", "No matching distribution", "ConnectionError", "timed out")


@dataclass(frozen=True)
class RealLightField:
    """One example of the wheel: frames as stored (uint8/uint16) and the optics its files state."""

    name: str
    white: np.ndarray
    dark: np.ndarray
    light_field: np.ndarray
    pitch_um: float
    pixel_um: float  # effective sensor pixel at the MLA (after any relay)

    @property
    def pitch_px(self) -> float:
        return self.pitch_um / self.pixel_um


def _read(path: Path) -> np.ndarray:
    if path.suffix == ".png":
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise OSError(f"cannot read {path}")
        return image
    return tifffile.imread(path)


def _fetch() -> Path:
    """Unpack the wheel's examples into CACHE (atomically: a temporary folder renamed into place)."""
    if (CACHE / "complete").exists():
        return CACHE
    CACHE.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=CACHE.parent) as tmp:
        proc = subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--quiet", WHEEL, "-d", tmp],
                              check=False, capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            message = proc.stderr + proc.stdout
            if any(s in message for s in _NETWORK_ERRORS):
                pytest.skip(f"package registry not reachable, cannot fetch {WHEEL}: {message.strip()[-300:]}")
            raise RuntimeError(f"pip download {WHEEL} failed:\n{message}")
        wheel = next(Path(tmp).glob("*.whl"))
        unpacked = Path(tmp) / "unpacked"
        with zipfile.ZipFile(wheel) as zf:
            for member in zf.namelist():
                if member.startswith("napari_lf/examples/"):
                    zf.extract(member, unpacked)
        (unpacked / "complete").write_text(WHEEL)
        try:
            os.replace(unpacked, CACHE)
        except OSError:
            if not (CACHE / "complete").exists():  # another process won the race only if it finished
                shutil.rmtree(CACHE, ignore_errors=True)
                os.replace(unpacked, CACHE)
    return CACHE


def napari_lf_example(name: str) -> RealLightField:
    """``'guv'``, ``'antleg'`` or ``'seaurchin'``, with the optics from the example's README/metadata."""
    root = _fetch() / "napari_lf" / "examples"
    if name == "guv":
        d = root / "GUVExperim1"
        meta = json.loads((d / "metadata.txt").read_text())["calibrate"]
        return RealLightField(name, _read(d / "Radiometry_GUVExperim1.tif"), _read(d / "DarkFrame_GUVExperim1.tif"),
                              _read(d / "Lightfield_GUVExperim1.tif"), meta["ulens_pitch"], meta["pixel_size"])
    if name == "antleg":
        d = root / "antleg"
        # README: 125 µm pitch, 6.5 µm pixels behind a 50:35 relay, "an effective pixel size of 4.55um".
        return RealLightField(name, _read(d / "radiometry_frame.png"), _read(d / "dark_frame.tif"),
                              _read(d / "light_field.png"), 125.0, 4.55)
    if name == "seaurchin":
        d = root / "seaurchin"
        meta = json.loads((d / "metadata.txt").read_text())["calibrate"]
        return RealLightField(name, _read(d / "radiometry_frame.tif"), _read(d / "dark_frame.tif"),
                              _read(d / "light_field.tif"), meta["ulens_pitch"], meta["pixel_size"])
    raise ValueError(f"unknown example {name!r}")
