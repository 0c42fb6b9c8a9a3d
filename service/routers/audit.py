"""The audit trail (admin): who submitted, cancelled, stopped, deleted, changed keys and programs, and when.
Read-only: the service appends lines as it makes the changes; no route edits or deletes one."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request

from api_schemas.audit import AuditEntry, AuditPage
from api_schemas.common import SafeText, error_responses
from service.deps import Service, admin, service
from service.routers.jobs import MAX_OFFSET, next_page
from service.store import AuditRecord, KeyRecord, utc

router = APIRouter(prefix="/audit", tags=["audit"])


def _entry(record: AuditRecord) -> AuditEntry:
    return AuditEntry(seq=record.seq, at=utc(record.at), actor=record.actor, actor_label=record.actor_label,
                      action=record.action, target=record.target, detail=record.detail)


@router.get("", response_model=AuditPage, summary="The audit trail, newest first",
            responses=error_responses(401, 403, 422))
def audit_trail(
    request: Request,
    since: Annotated[datetime | None, Query(description="Only lines from this time on (ISO 8601; UTC if no "
                                                        "offset is given).")] = None,
    actor: Annotated[SafeText | None, Query(max_length=64, description="Only this actor (a key id, `system`, "
                                                                       "`cli`, `file`).")] = None,
    action: Annotated[SafeText | None, Query(max_length=64, description="Only this action, e.g. "
                                                                        "`job.deleted`.")] = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
    _: KeyRecord = Depends(admin),
    svc: Service = Depends(service),
) -> AuditPage:
    if since is not None and since.tzinfo is None:
        since = since.replace(tzinfo=utc(0).tzinfo)
    records, total = svc.store.audit_trail(since=None if since is None else since.timestamp(), actor=actor,
                                           action=action, limit=limit, offset=offset)
    return AuditPage(items=[_entry(r) for r in records], total=total, limit=limit, offset=offset,
                     next=next_page(request, offset, limit, len(records), total))
