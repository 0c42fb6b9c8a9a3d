"""Who calls: OPC UA users are the service's API keys, with their roles.

A session authenticates with a UserName token whose password is an API key (the user name is only logged); the
key's role decides what its method calls may do, as over HTTP: ``viewer`` reads and browses, ``operator`` also
starts, stops and aborts jobs, resets and halts the head, ``admin`` everything. Without a token (anonymous) a
session is refused unless ``[opcua] allow_anonymous`` is set; then it is a viewer.

asyncua calls a method's handler without its session, so the caller is handed over in a context variable:
:class:`CallerRuleset` is asked for every request of a session just before the request is served, in the same
task, and sets :data:`CALLER` there.
"""

from __future__ import annotations

import hashlib
import logging
from contextvars import ContextVar
from dataclasses import dataclass

from asyncua import ua
from asyncua.crypto.permission_rules import SimpleRoleRuleset, User, UserRole

from service.auth import ROLES, AuthError, authenticate
from service.limits import FailureThrottle
from service.store import Store

log = logging.getLogger("omm3d.opcua")


@dataclass
class KeyUser(User):
    """An authenticated session: its API key's id (``None`` for an anonymous viewer) and role."""

    key_id: str | None = None
    omm3d_role: str = "viewer"


_WRITE = ua.NodeId(ua.ObjectIds.WriteRequest_Encoding_DefaultBinary)

CALLER: ContextVar[KeyUser | None] = ContextVar("omm3d_opcua_caller", default=None)
"""The user of the request being served (set by :class:`CallerRuleset`)."""


class ApiKeyUserManager:
    """asyncua's user manager: the password is an API key of ``store``.

    Failed logins are throttled as over HTTP (:class:`service.limits.FailureThrottle`), but per client
    application certificate rather than per address, which asyncua does not hand to the user manager: the
    certificate is proven by the secure channel's signature, so a client cannot fail under another's. A client that
    makes a new certificate for every attempt escapes it where ``client_certificates = "any"``; with a trust list it
    cannot (docs/opcua.md)."""

    def __init__(self, store: Store, *, allow_anonymous: bool, throttle: FailureThrottle | None = None) -> None:
        self.store = store
        self.allow_anonymous = allow_anonymous
        self.throttle = throttle or FailureThrottle()

    def get_user(self, iserver: object, username: str | None = None, password: str | None = None,
                 certificate: bytes | None = None) -> KeyUser | None:
        # Every session is an asyncua "User": its Admin role would allow adding and deleting nodes.
        if password is None:
            return KeyUser(role=UserRole.User, name="anonymous") if self.allow_anonymous else None
        client = f"OPC UA client certificate {hashlib.sha1(certificate).hexdigest()}" if certificate else \
            "OPC UA clients without a certificate"
        wait_s = self.throttle.retry_after_s(client)
        if wait_s:
            log.warning("OPC UA session refused for user %r: %d failed logins of the %s within %g s; next attempt "
                        "in %d s", username, self.throttle.max_failures, client, self.throttle.window_s, wait_s)
            return None
        try:
            record = authenticate(self.store, password)
        except AuthError as exc:
            self.throttle.failed(client)
            log.warning("OPC UA session refused for user %r: %s", username, exc)
            return None
        return KeyUser(role=UserRole.User, name=username or record.id, key_id=record.id, omm3d_role=record.role)


class CallerRuleset(SimpleRoleRuleset):
    """asyncua's role rules, no writes, and the hand-over of the caller to the method handlers.

    Nothing in the address space is a client's to write (the states, the live variables, the Machine Vision
    variables that the NodeSet2 marks writable): every Write request is refused, whatever the role."""

    def check_validity(self, user: User, action_type: object, body: object) -> bool:
        CALLER.set(user if isinstance(user, KeyUser) else None)
        if action_type == _WRITE:
            return False
        return super().check_validity(user, action_type, body)


def caller_may(store: Store, role: str) -> bool:
    """Whether the user of the request being served has ``role`` (or a higher one) now: a key revoked since the
    session began has no role any more."""
    user = CALLER.get()
    if user is None:
        return False
    if user.key_id is not None:
        record = store.key(user.key_id)
        if record is None or record.revoked_at is not None:
            return False
    return ROLES.index(user.omm3d_role) >= ROLES.index(role)
