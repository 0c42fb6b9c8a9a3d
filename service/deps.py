"""What endpoints depend on: the service's parts and the caller's API key."""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import Request, Security
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from drivers.instrument import Instrument
from service.auth import AuthError, require_role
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
    max_stack_pixels: int


# The dependencies are coroutines because they do no I/O: a sync one would wait for a worker thread, and the
# emergency stop must not queue behind the requests that hold them all.
async def service(request: Request) -> Service:
    return request.app.state.service


_bearer = HTTPBearer(auto_error=False, description="`Authorization: Bearer KEY`")
_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="`X-API-Key: KEY`")


async def caller(
    request: Request,
    bearer: HTTPAuthorizationCredentials | None = Security(_bearer),
    header_key: str | None = Security(_header),
) -> KeyRecord:
    """The key that :class:`service.limits.RequestGate` authenticated before the body was read; the two security
    schemes are declared here for the OpenAPI. Fails closed should a route ever lie outside the gate."""
    record = request.scope.get("state", {}).get("api_key")
    if record is None:
        raise AuthError("an API key is required: send `Authorization: Bearer KEY` or `X-API-Key: KEY`")
    return record


def _role(role: str):
    # The role is the security requirement's scope: OpenAPI 3.1 lets an API-key or HTTP scheme list the roles an
    # operation needs, so each operation's document names its role (tests/test_auth_matrix.py reads it there).
    async def check(key: KeyRecord = Security(caller, scopes=[role])) -> KeyRecord:
        require_role(key, role)
        return key

    check.__name__ = f"require_{role}"
    return check


viewer = _role("viewer")
operator = _role("operator")
admin = _role("admin")
