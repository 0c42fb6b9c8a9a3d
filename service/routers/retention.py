"""Retention (admin): what the configured policy (``[retention]``) deletes, as a dry run or now."""

from __future__ import annotations

from dataclasses import asdict

from fastapi import APIRouter, Depends

from api_schemas.audit import RetentionReport
from api_schemas.common import error_responses
from service import retention
from service.deps import Service, admin, service
from service.store import KeyRecord

router = APIRouter(prefix="/retention", tags=["retention"])


@router.get("", response_model=RetentionReport, summary="What the retention policy would delete now (dry run)",
            responses=error_responses(401, 403))
def preview(_: KeyRecord = Depends(admin), svc: Service = Depends(service)) -> RetentionReport:
    return RetentionReport(**asdict(retention.apply(svc.store, svc.data, svc.instrument.config.retention,
                                                    dry_run=True)))


@router.post("", response_model=RetentionReport, summary="Apply the retention policy now",
             responses=error_responses(401, 403))
def run(key: KeyRecord = Depends(admin), svc: Service = Depends(service)) -> RetentionReport:
    """What the service also does at start and daily: deletes the finished jobs and uploads older than
    `keep_days`, the raw frames of jobs older than `keep_raw_days`; an unset limit deletes nothing."""
    return RetentionReport(**asdict(retention.apply(svc.store, svc.data, svc.instrument.config.retention,
                                                    actor=key.id)))
