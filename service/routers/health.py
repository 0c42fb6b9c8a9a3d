"""``GET /api/v1/health``: the only endpoint without a key (for load balancers and the systemd watchdog)."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from api_schemas import Health
from api_schemas.common import error_responses
from service.deps import Service, service
from service.versions import software_version

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health, summary="Liveness; needs no API key",
            responses=error_responses(400))
def health(svc: Service = Depends(service)) -> Health:
    return Health(version=software_version(), instrument=svc.instrument.config.name,
                  emergency_stopped=svc.instrument.emergency_stopped)
