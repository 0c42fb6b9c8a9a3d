"""What endpoints depend on: the service's parts and the caller's API key."""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from drivers.instrument import Instrument
from service.auth import authenticate, require_role
from service.events import EventBus
from service.files import DataDir
from service.queue import JobQueue
from service.store import KeyRecord, Store


@dataclass
class Service:
    store: Store
    data: DataDir
    instrument: Instrument
    bus: EventBus
    queue: JobQueue
    max_upload_bytes: int


def service(request: Request) -> Service:
    return request.app.state.service


_bearer = HTTPBearer(auto_error=False, description="`Authorization: Bearer KEY`")
_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="`X-API-Key: KEY`")


def caller(
    svc: Service = Depends(service),
    bearer: HTTPAuthorizationCredentials | None = Security(_bearer),
    header_key: str | None = Security(_header),
) -> KeyRecord:
    return authenticate(svc.store, bearer.credentials if bearer is not None else header_key)


def _role(role: str):
    def check(key: KeyRecord = Depends(caller)) -> KeyRecord:
        require_role(key, role)
        return key

    check.__name__ = f"require_{role}"
    return check


viewer = _role("viewer")
operator = _role("operator")
admin = _role("admin")
