"""Stored, versioned micro-lens-array calibrations.

Layout (in the data directory)::

    DATA_DIR/calibrations/mla/0001/grid.json          the lenslet grid (processing.lightfield.LensletGrid JSON)
    DATA_DIR/calibrations/mla/0001/white.tiff         the averaged white image (flat-field correction of frames)
    DATA_DIR/calibrations/mla/0001/calibration.json   version, job, time, geometry, the grid's numbers
    DATA_DIR/calibrations/mla/current.json            which version is current

Every calibration gets the next number and is never overwritten, so the history stays and any measurement can be
reproduced with the calibration it recorded. The version string is ``mla-NNNN-`` + the first 12 hex digits of the
grid file's SHA-256. A version directory is written under a temporary name and renamed into place whole, and
``current.json`` is replaced atomically after it, so a crash leaves either the old or the new calibration current.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import threading
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import tifffile

from processing.lightfield import LensletGrid, MlaGeometry
from service.files import sha256_of, write_json

NO_CALIBRATION = "no MLA calibration: run a calibrate_mla job"


class NoCalibration(LookupError):
    """No MLA calibration has been stored yet."""

    def __init__(self) -> None:
        super().__init__(NO_CALIBRATION)


@dataclass(frozen=True)
class MlaCalibration:
    version: str
    grid: LensletGrid
    white: np.ndarray
    geometry: MlaGeometry
    record: dict
    """The contents of ``calibration.json``."""


def grid_summary(grid: LensletGrid) -> dict:
    """The numbers of a grid a report shows (not the per-lens arrays)."""
    return {"lenslets": int(len(grid.centers_px)), "lit": int(grid.lit.sum()), "pitch_px": float(grid.pitch_px),
            "rotation_deg": float(np.degrees(grid.rotation_rad)), "packing": grid.packing,
            "offset_px": [float(v) for v in grid.offset_px], "residual_rms_px": float(grid.residual_rms_px),
            "n_fit": int(grid.n_fit), "distortion_terms": int(len(grid.distortion_px)),
            "image_shape": [int(v) for v in grid.image_shape]}


class MlaCalibrations:
    """The calibrations under ``root`` (``DATA_DIR/calibrations/mla``)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._lock = threading.Lock()

    def _dir(self, number: int) -> Path:
        return self.root / f"{number:04d}"

    def _numbers(self) -> list[int]:
        if not self.root.is_dir():
            return []
        return sorted(int(p.name) for p in self.root.iterdir() if p.is_dir() and p.name.isdigit())

    def save(self, grid: LensletGrid, white: np.ndarray, geometry: MlaGeometry, *, job: str, frames: int) -> dict:
        """Store a new calibration and make it current; returns its ``calibration.json`` record."""
        with self._lock:
            numbers = self._numbers()
            number = (numbers[-1] + 1) if numbers else 1
            self.root.mkdir(parents=True, exist_ok=True)
            tmp = self.root / f".tmp-{secrets.token_hex(4)}-{number:04d}"
            tmp.mkdir()
            try:
                grid.save(tmp / "grid.json")
                tifffile.imwrite(tmp / "white.tiff", white.astype(np.float32))
                version = f"mla-{number:04d}-{sha256_of(tmp / 'grid.json')[:12]}"
                record = {"version": version, "number": number, "job": job,
                          "created_at": datetime.now(timezone.utc).isoformat(), "white_frames": int(frames),
                          "geometry": asdict(geometry), "grid": grid_summary(grid)}
                write_json(tmp / "calibration.json", record)
                os.replace(tmp, self._dir(number))
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
            write_json(self.root / "current.json", {"version": version, "number": number})
            return record

    def history(self) -> list[dict]:
        """Every stored calibration's record, oldest first."""
        return [json.loads((self._dir(n) / "calibration.json").read_text(encoding="utf-8")) for n in self._numbers()]

    def current_record(self) -> dict | None:
        pointer = self.root / "current.json"
        if not pointer.exists():
            return None
        number = json.loads(pointer.read_text(encoding="utf-8"))["number"]
        return json.loads((self._dir(number) / "calibration.json").read_text(encoding="utf-8"))

    def current(self) -> MlaCalibration:
        """The current calibration; raises :class:`NoCalibration` when there is none."""
        record = self.current_record()
        if record is None:
            raise NoCalibration()
        folder = self._dir(record["number"])
        return MlaCalibration(version=record["version"], grid=LensletGrid.load(folder / "grid.json"),
                              white=tifffile.imread(folder / "white.tiff"),
                              geometry=MlaGeometry(**record["geometry"]), record=record)
