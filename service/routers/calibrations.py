"""Calibrations: the stored, versioned micro-lens-array grids (made by ``calibrate_mla`` jobs)."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from api_schemas.calibrations import MlaCalibrationList
from api_schemas.common import error_responses
from service.deps import Service, service, viewer
from service.store import KeyRecord

router = APIRouter(prefix="/calibrations", tags=["calibrations"])


@router.get("/mla", response_model=MlaCalibrationList, summary="MLA calibrations, newest first",
            responses=error_responses(401))
def mla_calibrations(_: KeyRecord = Depends(viewer), svc: Service = Depends(service)) -> MlaCalibrationList:
    """Every lenslet-grid calibration the service has stored, and which one is current. A new one is made by
    submitting `{"kind": "calibrate_mla"}`; its grid (every centre) is that job's `grid.json` result."""
    calibrations = svc.queue.calibrations
    current = calibrations.current_record()
    return MlaCalibrationList(current=None if current is None else current["version"],
                              items=list(reversed(calibrations.history())))
