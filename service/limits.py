"""Request-size limit for uploads, applied before anything reads the body.

FastAPI parses a multipart body before the endpoint (and its key check) runs, so the limit has to sit in front of
the application: a request to a limited path must declare its ``Content-Length`` (411 otherwise) and stay within
the limit (413 otherwise); the server (uvicorn) refuses bodies longer than they declared.
"""

from __future__ import annotations

import json

_MULTIPART_SLACK_BYTES = 64 * 1024  # boundaries and part headers around the file itself


class BodyLimit:
    """ASGI middleware limiting the body of requests whose path starts with ``prefix`` to ``max_bytes``."""

    def __init__(self, app, *, prefix: str, max_bytes: int) -> None:
        self.app = app
        self.prefix = prefix
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http" and scope["method"] == "POST" and scope["path"].startswith(self.prefix):
            headers = dict(scope["headers"])
            declared = headers.get(b"content-length")
            if declared is None or not declared.isdigit():
                await _refuse(send, 411, "file: uploads must declare their Content-Length")
                return
            if int(declared) > self.max_bytes + _MULTIPART_SLACK_BYTES:
                await _refuse(send, 413, f"file: the upload of {int(declared)} bytes exceeds the limit of "
                                         f"{self.max_bytes} bytes")
                return
        await self.app(scope, receive, send)


async def _refuse(send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail, "errors": [{"field": "file", "message": detail[len("file: "):]}]}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})
