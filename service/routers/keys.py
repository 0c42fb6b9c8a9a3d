"""API keys (admin): create, list, revoke."""

from __future__ import annotations


from fastapi import APIRouter, Depends, Response

from api_schemas import ApiKey, KeyCreate, NewApiKey
from api_schemas.common import error_responses
from service.auth import issue_key
from service.deps import Service, admin, service, viewer
from service.errors import ApiError
from service.store import KeyRecord, utc

router = APIRouter(prefix="/keys", tags=["keys"])


def _resource(record: KeyRecord) -> ApiKey:
    return ApiKey(id=record.id, role=record.role, label=record.label, created_at=utc(record.created_at),
                  revoked_at=utc(record.revoked_at), expires_at=utc(record.expires_at))


@router.get("", response_model=list[ApiKey], summary="All keys (never their secrets)",
            responses=error_responses(401, 403))
def list_keys(_: KeyRecord = Depends(admin), svc: Service = Depends(service)) -> list[ApiKey]:
    return [_resource(k) for k in svc.store.keys()]


@router.get("/me", response_model=ApiKey, summary="The caller's own key (its role decides what it may do)",
            responses=error_responses(401))
def me(key: KeyRecord = Depends(viewer)) -> ApiKey:
    return _resource(key)


@router.post("", status_code=201, response_model=NewApiKey, summary="Create a key; its secret is shown once",
             responses=error_responses(401, 403, 422))
def create(body: KeyCreate, key: KeyRecord = Depends(admin), svc: Service = Depends(service)) -> NewApiKey:
    secret, record = issue_key(svc.store, body.role, body.label, expires_in_days=body.expires_in_days,
                               actor=key.id)
    return NewApiKey(key=secret, **_resource(record).model_dump())


@router.delete("/{key_id}", status_code=204, summary="Revoke a key", responses=error_responses(401, 403, 404))
def revoke(key_id: str, key: KeyRecord = Depends(admin), svc: Service = Depends(service)) -> Response:
    if not svc.store.revoke_key(key_id, key.id):
        raise ApiError(404, f"no active key {key_id!r}", field="key_id")
    return Response(status_code=204)
