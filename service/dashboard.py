"""The operator's dashboard (``service/static``): plain HTML, CSS and JavaScript modules served at ``/``.

It talks to the service only through the public API under ``/api/v1``, so it is mounted last: every API route
matches first. The pages load nothing from elsewhere; the Content-Security-Policy makes the browser enforce that.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).resolve().with_name("static")

# Same origin only; blob: for the snapshots and result images the pages fetch with the key and show locally.
CONTENT_SECURITY_POLICY = ("default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; "
                           "style-src 'self'; script-src 'self'; object-src 'none'; base-uri 'none'; "
                           "frame-ancestors 'none'")


class _DashboardFiles(StaticFiles):
    def file_response(self, *args, **kwargs):
        response = super().file_response(*args, **kwargs)
        response.headers["Content-Security-Policy"] = CONTENT_SECURITY_POLICY
        response.headers["X-Content-Type-Options"] = "nosniff"
        # Revalidate every time (ETag): after an update the operator never runs yesterday's scripts.
        response.headers["Cache-Control"] = "no-cache"
        return response


def mount(app: FastAPI) -> None:
    """Serve the dashboard at ``/`` (``index.html``) on ``app``; call after the API routers are included."""
    app.mount("/", _DashboardFiles(directory=STATIC_DIR, html=True), name="dashboard")
