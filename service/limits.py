"""What a request must pass: before the application reads a byte of its body, the key, the failed-key throttle and
the body cap; at submission, the camera's ranges (:func:`check_camera_settings`).

FastAPI reads (and for multipart, spools to disk) a request's body before the endpoint's dependencies run, so a
key checked there comes too late: a client without a key could make the server hold hundreds of megabytes before
its 401. :class:`RequestGate` sits in front of the application and, for every API path but the public ones,

1. answers 429 with ``Retry-After`` to a client that failed authentication too often (:class:`FailureThrottle`),
2. authenticates the key from the headers (401 otherwise, counted as a failure) and hands the record to the
   endpoint in ``request.state.api_key`` (:func:`service.deps.caller`), roles being checked there,
3. answers what routing would get wrong or echo: a path segment longer than any id (404, without repeating it),
   ``OPTIONS`` (204 with the path's ``Allow``), and, in place of the application's 405, a method the path does not
   have (405 with the right ``Allow``: Starlette's names only the first route that matches the path) or a path no
   route has (404),
4. caps the body: uploads must declare their ``Content-Length`` (411) within the upload limit (413); every other
   request may send at most the JSON limit, declared (413 at once) or chunked (413 once the count passes it),
5. answers 507 to a ``POST`` that would write data (anything but the direct instrument commands, which must work on
   a full disk) while the data directory has less than ``min_free_bytes`` free, plus an upload's declared size
   (:func:`service.diskspace.check_free_space`).
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import OrderedDict, deque

import anyio
import anyio.to_thread
from starlette.exceptions import HTTPException
from starlette.routing import Match, Mount

from api_schemas.common import error_responses
from drivers.camera.base import Camera
from drivers.camera.simulated import EXPOSURE_RANGE_US, GAIN_RANGE_DB, SimulatedCamera
from service.auth import AuthError, authenticate
from service.diskspace import DEFAULT_MIN_FREE_BYTES, NotEnoughSpace, check_free_space
from service.errors import ApiError
from service.store import Store

_MULTIPART_SLACK_BYTES = 64 * 1024  # boundaries and part headers around the file itself
DEFAULT_MAX_JSON_BYTES = 1 << 20
"""Largest body of a request other than an upload; the largest valid job spec or program is a few kB."""
DEFAULT_MAX_AUTH_FAILURES = 20
DEFAULT_AUTH_WINDOW_S = 60.0
_AUTH_THREADS = 4
_TRACKED_CLIENTS = 10_000  # bounds the throttle's memory when many addresses fail (the oldest are forgotten)
MAX_ID_CHARS = 128
"""Longest path segment: every id and name in a path is a plain file name of at most 128 characters
(:func:`service.files.safe_name`)."""


class FailureThrottle:
    """Failed authentications per client address: after ``max_failures`` within ``window_s`` the client waits
    until the oldest of them leaves the window. Thread-safe (failures are recorded from the worker threads)."""

    def __init__(self, *, max_failures: int = DEFAULT_MAX_AUTH_FAILURES,
                 window_s: float = DEFAULT_AUTH_WINDOW_S) -> None:
        if max_failures < 1:
            raise ValueError(f"max_failures: must be >= 1, got {max_failures!r}")
        if not window_s > 0:
            raise ValueError(f"window_s: must be > 0, got {window_s!r}")
        self.max_failures = max_failures
        self.window_s = window_s
        self._failures: OrderedDict[str, deque[float]] = OrderedDict()
        self._lock = threading.Lock()

    def _recent(self, client: str, now: float) -> deque[float]:
        times = self._failures.get(client, deque())
        while times and times[0] <= now - self.window_s:
            times.popleft()
        return times

    def retry_after_s(self, client: str) -> int:
        """Whole seconds ``client`` must wait before its next attempt; 0 if it may try now."""
        now = time.monotonic()
        with self._lock:
            times = self._recent(client, now)
            if len(times) < self.max_failures:
                return 0
            return max(1, math.ceil(times[-self.max_failures] + self.window_s - now))

    def failed(self, client: str) -> None:
        now = time.monotonic()
        with self._lock:
            times = self._recent(client, now)
            times.append(now)
            self._failures[client] = times
            self._failures.move_to_end(client)
            while len(self._failures) > _TRACKED_CLIENTS:
                self._failures.popitem(last=False)


def key_from_headers(headers: dict[bytes, bytes]) -> str | None:
    """The key of ``Authorization: Bearer KEY`` or ``X-API-Key: KEY`` (the bearer wins, as in the OpenAPI)."""
    scheme, _, credentials = headers.get(b"authorization", b"").decode("latin-1").partition(" ")
    if scheme.lower() == "bearer" and credentials.strip():
        return credentials.strip()
    header = headers.get(b"x-api-key", b"").decode("latin-1").strip()
    return header or None


class RequestGate:
    """ASGI middleware: throttle, key and body cap for the paths under ``prefix`` (see the module docstring)."""

    def __init__(self, app, *, store: Store, prefix: str, public: tuple[str, ...], upload_prefix: str,
                 max_upload_bytes: int, max_json_bytes: int, throttle: FailureThrottle, data_root=None,
                 min_free_bytes: int = DEFAULT_MIN_FREE_BYTES) -> None:
        self.app = app
        self.store = store
        self.prefix = prefix
        self.public = public
        self.upload_prefix = upload_prefix
        self.max_upload_bytes = max_upload_bytes
        self.max_json_bytes = max_json_bytes
        self.throttle = throttle
        self.data_root = data_root  # None: no free-space check
        self.min_free_bytes = min_free_bytes
        self._auth_threads: anyio.CapacityLimiter | None = None  # made on the event loop, at the first request

    async def __call__(self, scope, receive, send) -> None:
        path = scope.get("path", "")
        if scope["type"] != "http" or not path.startswith(self.prefix) or path in self.public:
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        client = (scope.get("client") or ("unknown", 0))[0]
        wait_s = self.throttle.retry_after_s(client)
        if wait_s:
            await _refuse(send, 429, f"too many failed authentications from {client}; retry in {wait_s} s",
                          [(b"retry-after", str(wait_s).encode())])
            return
        key = key_from_headers(headers)
        try:
            # The database lookup runs in a worker thread, never on the event loop, and in threads of its own: a key
            # check (the emergency stop's too) never waits for the worker threads that slow endpoints hold.
            if self._auth_threads is None:
                self._auth_threads = anyio.CapacityLimiter(_AUTH_THREADS)
            record = await anyio.to_thread.run_sync(authenticate, self.store, key, limiter=self._auth_threads)
        except AuthError as exc:
            if key is not None:  # a wrong key is a guess; a missing one (a page opened before login) is not
                self.throttle.failed(client)
            await _refuse(send, 401, str(exc), [(b"www-authenticate", b"Bearer")])
            return
        scope.setdefault("state", {})["api_key"] = record
        if await self._answered_before_routing(scope, send):
            return
        declared = headers.get(b"content-length")
        if await self._short_of_space(scope, declared, send):
            return
        if scope["method"] == "POST" and path.startswith(self.upload_prefix):
            if declared is None or not declared.isdigit():
                await _refuse(send, 411, "file: uploads must declare their Content-Length", field="file")
                return
            if int(declared) > self.max_upload_bytes + _MULTIPART_SLACK_BYTES:
                await _refuse(send, 413, f"file: the upload of {int(declared)} bytes exceeds the limit of "
                                         f"{self.max_upload_bytes} bytes", field="file")
                return
            await _routed(self.app, scope, receive, send)  # uvicorn refuses a body longer than it declared
            return
        if declared is not None and declared.isdigit() and int(declared) > self.max_json_bytes:
            await _refuse(send, 413, _too_large(self.max_json_bytes), field="body")
            return
        await _routed(self.app, scope, _counting(receive, self.max_json_bytes), send)


    async def _short_of_space(self, scope, declared: bytes | None, send) -> bool:
        if self.data_root is None or scope["method"] != "POST" or scope["path"].startswith(f"{self.prefix}instrument/"):
            return False
        upload = scope["path"].startswith(self.upload_prefix) and declared is not None and declared.isdigit()
        try:
            check_free_space(self.data_root, min_free_bytes=self.min_free_bytes,
                             incoming_bytes=int(declared) if upload else 0)
        except NotEnoughSpace as exc:
            await _refuse(send, 507, str(exc))
            return True
        return False

    async def _answered_before_routing(self, scope, send) -> bool:
        longest = max(len(part) for part in scope["path"].split("/"))
        if longest > MAX_ID_CHARS:
            await _refuse(send, 404, f"path: a segment of {longest} characters is longer than any id or name "
                                     f"({MAX_ID_CHARS} at most)", field="path")
            return True
        if scope["method"] == "OPTIONS":
            await _answer_method(scope, send)
            return True
        return False


async def _answer_method(scope, send) -> None:
    """OPTIONS: 204 with the path's ``Allow``; another method the path lacks: 405 with it; a path no route has:
    the router's 404 (else the dashboard's mount at / would answer, with its own ``Allow``). Probing the routes
    costs milliseconds, so it is done only for these answers."""
    allowed = _allowed_methods(scope)
    if not allowed:
        await _refuse(send, 404, "Not Found")
        return
    allow = [(b"allow", ", ".join(sorted(allowed | {"OPTIONS"})).encode())]
    if scope["method"] == "OPTIONS":
        await send({"type": "http.response.start", "status": 204, "headers": allow})
        await send({"type": "http.response.body", "body": b""})
    else:
        await _refuse(send, 405, f"method: {scope['method']} is not allowed here; allowed: {allow[0][1].decode()}",
                      allow, field="method")


async def _routed(app, scope, receive, send) -> None:
    """``app`` answering the request, except that its 405 (Starlette's, whose ``Allow`` names only the first route
    with the path, or the dashboard mount's) is replaced by :func:`_answer_method`'s."""
    replaced = False

    async def sending(message) -> None:
        nonlocal replaced
        if message["type"] == "http.response.start" and message["status"] == 405:
            replaced = True
        if not replaced:
            await send(message)

    await app(scope, receive, sending)
    if replaced:
        await _answer_method(scope, send)


_METHODS = ("DELETE", "GET", "HEAD", "PATCH", "POST", "PUT")


def _allowed_methods(scope) -> set[str]:
    """The methods for which a route of the application (``scope["app"]``, set by Starlette) has this path, probed
    through the routes' own ``matches`` (FastAPI nests included routers, so the routes' methods are not listed
    flat); a mount (the dashboard, at ``/``) matches any method and counts for none."""
    routes = [route for route in getattr(scope.get("app"), "routes", ()) if not isinstance(route, Mount)]
    return {method for method in _METHODS
            if any(route.matches({**scope, "method": method})[0] is Match.FULL for route in routes)}


def document_space_check(app, prefix: str) -> None:
    """Make ``app``'s OpenAPI document the 507 of :meth:`RequestGate._short_of_space` on every operation it applies
    to (each ``POST`` under ``prefix`` but the instrument commands): the routes' own ``responses`` do not know it."""
    build = app.openapi
    _507 = {"description": error_responses(507)[507]["description"],
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}}}

    def openapi() -> dict:
        first = app.openapi_schema is None
        spec = build()  # FastAPI builds it once and keeps it in app.openapi_schema
        if first:
            for path, item in spec["paths"].items():
                if "post" in item and path.startswith(prefix) and not path.startswith(f"{prefix}instrument/"):
                    item["post"]["responses"].setdefault("507", _507)
        return spec

    app.openapi = openapi


def _too_large(limit: int) -> str:
    return f"body: the request body exceeds the limit of {limit} bytes"


def _counting(receive, limit: int):
    """``receive`` that raises 413 once more than ``limit`` body bytes arrived (a chunked body declares none).
    FastAPI passes an ``HTTPException`` raised while reading the body on to the exception handlers."""
    count = 0

    async def counted():
        nonlocal count
        message = await receive()
        if message["type"] == "http.request":
            count += len(message.get("body", b""))
            if count > limit:
                raise HTTPException(413, _too_large(limit))
        return message

    return counted


async def _refuse(send, status: int, detail: str, headers: list[tuple[bytes, bytes]] = (), *,
                  field: str | None = None) -> None:
    errors = [{"field": field, "message": detail[len(field) + 2:]}] if field else []
    body = json.dumps({"detail": detail, "errors": errors}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            *headers]})
    await send({"type": "http.response.body", "body": body})


def camera_ranges(camera: Camera) -> dict[str, tuple[float, float]]:
    """The ``exposure_us`` and ``gain_db`` ranges ``camera`` accepts, where it states them before a write.

    The simulated camera states them as constants; a GenICam camera reads them from its nodes while it is
    configured (its ``configure`` refuses a value outside them, naming the field), so none are known here."""
    if isinstance(camera, SimulatedCamera):
        return {"exposure_us": EXPOSURE_RANGE_US, "gain_db": GAIN_RANGE_DB}
    return {}


def check_camera_settings(camera: Camera, **values: float | None) -> None:
    """422 naming the field for an ``exposure_us`` or ``gain_db`` outside what ``camera`` accepts, so a job with
    one is refused at submission instead of failing when it reaches the camera."""
    for field, (low, high) in camera_ranges(camera).items():
        value = values.get(field)
        if value is not None and not low <= value <= high:
            unit = "µs" if field == "exposure_us" else "dB"
            raise ApiError(422, f"{value:g} {unit} is outside the camera's range {low:g}..{high:g} {unit}",
                           field=field)
