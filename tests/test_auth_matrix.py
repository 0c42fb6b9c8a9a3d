"""The auth matrix (issue 18): every operation of a running server's OpenAPI document x every identity.

Where an operation's role comes from: its OpenAPI security requirements. OpenAPI 3.1 lets a requirement of an
API-key or HTTP scheme list the roles the operation needs (the array is otherwise for OAuth scopes), and
``service.deps`` declares each role check as ``Security(caller, scopes=[role])``, so FastAPI writes
``[{"HTTPBearer": ["operator"]}, {"APIKeyHeader": ["operator"]}]`` into the document that clients read too. An
operation with no ``security`` at all is public and must answer without a key. Anything else fails the test: a
requirement without exactly one known role, or a route the gate guards that the document calls public. The
matrix is built from the document, so a route added later is in it without touching this file.

The calls that pass authentication carry a JSON body no operation accepts (``[]``) and ids that do not exist, so a
route answers 404 or 422 rather than doing anything; the commands without a body (home, reset, reconnect) run on
the simulated head, which has no hardware to move. The stop's body is refused (422), so it never latches.
"""

from __future__ import annotations

import httpx
import pytest

from service.auth import ROLES
from tests.test_api_support import ServerProcess, write_config
from tests.test_security import _client_at, _operations

IDENTITIES = ("none", "malformed", "revoked", *ROLES)
MISSING = "an API key is required: send `Authorization: Bearer KEY` or `X-API-Key: KEY`"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("auth-matrix")
    srv = ServerProcess(root / "data", write_config(root / "head.toml", "step", 30.0)).start()
    yield srv
    srv.stop()


def _new_key(admin: httpx.Client, role: str) -> dict:
    answer = admin.post("/api/v1/keys", json={"role": role, "label": f"matrix {role}"})
    assert answer.status_code == 201, answer.text
    return answer.json()


@pytest.fixture(scope="module")
def keys(server) -> dict[str, dict]:
    """A key per role and a revoked one (its record with ``key``, the secret)."""
    with server.http() as admin:
        made = {role: _new_key(admin, role) for role in ROLES}
        made["revoked"] = _new_key(admin, "admin")  # the highest role: only the revocation can refuse it
        assert admin.delete(f"/api/v1/keys/{made['revoked']['id']}").status_code == 204
    return made


def required_role(operation: dict) -> str | None:
    """The role an operation's document requires, or None for a public one; AssertionError if it says none."""
    if "security" not in operation:
        return None
    schemes = {name for requirement in operation["security"] for name in requirement}
    roles = {role for requirement in operation["security"] for scopes in requirement.values() for role in scopes}
    assert schemes == {"HTTPBearer", "APIKeyHeader"}, (operation["operationId"], operation["security"])
    assert len(roles) == 1 and roles <= set(ROLES), (operation["operationId"], operation["security"])
    return roles.pop()


def test_the_role_of_every_operation_is_derivable_from_the_document(server):
    operations = _operations(server)
    assert len(operations) >= 30
    roles = {(method, path): required_role(operation) for method, path, operation in operations}
    # A few the service's design fixes, so that a wrong derivation cannot pass unnoticed.
    assert roles[("GET", "/api/v1/health")] is None
    assert roles[("GET", "/api/v1/jobs")] == "viewer"
    assert roles[("POST", "/api/v1/instrument/stop")] == "operator"
    assert roles[("POST", "/api/v1/keys")] == "admin"
    assert set(roles.values()) == {None, *ROLES}


def _expected(identity: str, role: str | None, keys: dict[str, dict]) -> tuple[int, str] | None:
    """The auth error ``identity`` must get from an operation needing ``role``; None: not an auth error."""
    if role is None:
        return None
    if identity == "none":
        return 401, MISSING
    if identity == "malformed":
        return 401, "unknown API key"
    if identity == "revoked":
        return 401, f"API key {keys['revoked']['id']} was revoked"
    if ROLES.index(identity) < ROLES.index(role):
        return 403, f"this needs the {role} role; key {keys[identity]['id']} is {identity}"
    return None


def _headers(identity: str, keys: dict[str, dict]) -> dict[str, str]:
    if identity == "none":
        return {}
    secret = "omm3d_deadbeef" if identity == "malformed" else keys[identity]["key"]
    # Both documented schemes: the viewer and the admin send a bearer token, the others X-API-Key.
    if identity in ("viewer", "admin"):
        return {"Authorization": f"Bearer {secret}"}
    return {"X-API-Key": secret}


def test_every_operation_answers_every_identity_as_its_role_says(server, keys):
    operations = _operations(server)
    mismatches = []
    for index, (method, path, operation) in enumerate(operations):
        role = required_role(operation)
        # Each operation's failing keys come from an address of its own: the throttle allows 20 failures per
        # address and minute, the matrix makes two per operation (a missing key is not counted).
        with _client_at(server, f"127.0.9.{index + 1}", "") as client:
            client.headers.pop("X-API-Key")
            for identity in IDENTITIES:
                body = b"[]" if method in ("POST", "PUT", "PATCH") else None
                answer = client.request(method, path, content=body,
                                        headers={"Content-Type": "application/json", **_headers(identity, keys)})
                expected = _expected(identity, role, keys)
                got = (answer.status_code, answer.json()["detail"]) if answer.status_code in (401, 403) else None
                if got != expected or str(answer.status_code) not in operation["responses"]:
                    mismatches.append((method, path, identity, answer.status_code, answer.text[:200]))
    assert mismatches == []
    with server.http() as admin:  # the matrix must have left the head as it found it
        status = admin.get("/api/v1/instrument").json()
        assert status["emergency_stopped"] is False
