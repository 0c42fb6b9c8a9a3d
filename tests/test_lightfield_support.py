"""Shared pieces of the light-field tests: the real microscope light fields of the napari-LF wheel, fetched once.

The napari-LF 0.1.7 wheel on PyPI ships three real light-field images with their white (radiometry) and dark frames
in ``napari_lf/examples/``. The wheel is fetched with pip and the examples are unpacked under
``<venv>/omm3d-testdata/napari-LF-0.1.7/``; a test that needs them is skipped, with the reason, only when the
package registry cannot be reached.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from bench import realoptics_data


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
    """The wheel's examples, unpacked once into the shared test-data cache (bench/realoptics_data.py's fetch)."""
    try:
        return realoptics_data.fetch(*realoptics_data.LIGHT_FIELDS)
    except realoptics_data.Unavailable as exc:
        pytest.skip(f"package registry not reachable: {exc}")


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
