"""API keys with roles.

A key reads ``omm3d_<id>_<secret>``. Only the SHA-256 of the whole key is stored: the secret is 32 random bytes,
so a fast hash is as strong as a slow one here, and the id finds the row without scanning. Roles are ordered:
``viewer`` reads, ``operator`` also submits and cancels jobs and drives the hardware, ``admin`` also manages keys
and reads the configuration. A key may expire (``expires_in_days``): from then on it is refused like a revoked
one, which the failed-authentication throttle counts as a failure.

The functions at the bottom (:func:`create_key`, :func:`list_keys`, :func:`revoke_key`) work on a data directory
without a running server, for ``omm3d keys``.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from pathlib import Path

from service.store import SYSTEM, KeyRecord, Store, utc

ROLES = ("viewer", "operator", "admin")
MAX_EXPIRY_DAYS = 3650
"""The longest expiry a key may be given (ten years; longer is "never", which is no expiry at all)."""
CLI = "cli"
"""The audit actor of ``omm3d keys`` (whoever can write the data directory)."""
_PREFIX = "omm3d"
_DAY_S = 86400.0


class AuthError(Exception):
    """No key, an unknown key, or a revoked key (401); ``forbidden`` for a key whose role is too low (403)."""

    def __init__(self, message: str, *, forbidden: bool = False) -> None:
        self.forbidden = forbidden
        super().__init__(message)


def _hash(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def issue_key(store: Store, role: str, label: str = "", *, expires_in_days: float | None = None,
              actor: str = SYSTEM) -> tuple[str, KeyRecord]:
    """Create a key (valid for ``expires_in_days``, or until revoked), audited as made by ``actor``; returns the
    secret (shown once) and its record."""
    if role not in ROLES:
        raise ValueError(f"role: must be one of {', '.join(ROLES)}, got {role!r}")
    if expires_in_days is not None and not 0 < expires_in_days <= MAX_EXPIRY_DAYS:
        raise ValueError(f"expires_in_days: must be more than 0 and at most {MAX_EXPIRY_DAYS}, "
                         f"got {expires_in_days!r}")
    key_id = secrets.token_hex(4)
    key = f"{_PREFIX}_{key_id}_{secrets.token_urlsafe(32)}"
    now = time.time()
    record = KeyRecord(id=key_id, hash=_hash(key), role=role, label=label, created_at=now,
                       expires_at=None if expires_in_days is None else now + expires_in_days * _DAY_S)
    store.add_key(record, actor)
    return key, record


def authenticate(store: Store, key: str | None) -> KeyRecord:
    """The record of a valid, unrevoked, unexpired key; :class:`AuthError` otherwise."""
    if not key:
        raise AuthError("an API key is required: send `Authorization: Bearer KEY` or `X-API-Key: KEY`")
    parts = key.split("_", 2)
    record = store.key(parts[1]) if len(parts) == 3 and parts[0] == _PREFIX else None
    if record is None or not hmac.compare_digest(record.hash, _hash(key)):
        raise AuthError("unknown API key")
    if record.revoked_at is not None:
        raise AuthError(f"API key {record.id} was revoked")
    if record.expires_at is not None and time.time() >= record.expires_at:
        raise AuthError(f"API key {record.id} expired at {utc(record.expires_at).isoformat(timespec='seconds')}")
    return record


def require_role(record: KeyRecord, role: str) -> None:
    if ROLES.index(record.role) < ROLES.index(role):
        raise AuthError(f"this needs the {role} role; key {record.id} is {record.role}", forbidden=True)


def create_key(data_dir: str | Path, role: str, label: str = "", expires_in_days: float | None = None
               ) -> tuple[str, KeyRecord]:
    """``omm3d keys create``: a new key in the data directory's database."""
    store = Store(data_dir)
    try:
        return issue_key(store, role, label, expires_in_days=expires_in_days, actor=CLI)
    finally:
        store.close()


def list_keys(data_dir: str | Path) -> list[KeyRecord]:
    """``omm3d keys list``: every key (hashes, never secrets), revoked ones included."""
    store = Store(data_dir)
    try:
        return store.keys()
    finally:
        store.close()


def revoke_key(data_dir: str | Path, key_id: str) -> None:
    """``omm3d keys revoke ID``; ``ValueError`` naming the id if there is no such active key."""
    store = Store(data_dir)
    try:
        if not store.revoke_key(key_id, CLI):
            raise ValueError(f"key_id: no active key {key_id!r}")
    finally:
        store.close()
