"""Stored micro-lens-array calibrations (``GET /api/v1/calibrations/mla``)."""

from __future__ import annotations

from datetime import datetime

from pydantic import Field

from api_schemas.common import Model


class MlaGridSummary(Model):
    """The numbers of a lenslet grid (the per-lens centres are in the calibration job's `grid.json`)."""

    lenslets: int = Field(description="Lattice sites whose lenslet image lies wholly on the sensor.")
    lit: int = Field(description="Of those, lenslets bright enough to be used (not dead, inside the field).")
    pitch_px: float = Field(description="Lenslet pitch, sensor pixels.")
    rotation_deg: float = Field(description="Grid rotation against the sensor's +x axis, degrees.")
    packing: str = Field(description="`rectangular` or `hexagonal`.")
    offset_px: list[float] = Field(description="Centre (x, y) of the lenslet nearest the image centre, px.")
    residual_rms_px: float = Field(description="RMS distance of the measured centres from the fitted lattice, px.")
    n_fit: int = Field(description="Lenslets used in the lattice fit.")
    distortion_terms: int = Field(description="Polynomial distortion terms the fit kept (0: affine lattice).")
    image_shape: list[int] = Field(description="(height, width) of the white image, px.")


class MlaGeometrySummary(Model):
    """Optics that turn disparity into height (processing.lightfield.MlaGeometry)."""

    pitch_um: float
    focal_length_um: float
    gap_um: float = Field(description="MLA-to-sensor distance.")
    pixel_um: float = Field(description="Sensor pixel pitch.")
    magnification: float
    height_scale: float = Field(description="Factor on heights above the focal plane (1 = design data).")


class MlaCalibration(Model):
    version: str = Field(description="`mla-NNNN-` + 12 hex digits of the grid's SHA-256; recorded by every "
                                     "snapshot and burst that uses it.", examples=["mla-0002-3fa9c0d17b2e"])
    number: int = Field(description="Sequence number, from 1.")
    job: str = Field(description="The calibrate_mla job that made it.")
    created_at: datetime
    white_frames: int = Field(description="Frames averaged into the white image.")
    geometry: MlaGeometrySummary
    grid: MlaGridSummary


class MlaCalibrationList(Model):
    current: str | None = Field(description="Version used by new snapshots and bursts; null before the first "
                                            "calibrate_mla job.")
    items: list[MlaCalibration] = Field(description="Every stored calibration, newest first.")
