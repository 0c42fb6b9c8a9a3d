"""The measurement service: REST API, persistent job queue, CLI.

:mod:`service.app` builds the FastAPI application (one router per resource in :mod:`service.routers`);
:mod:`service.server` runs it (``omm3d serve``); :mod:`service.queue` runs the jobs (:mod:`service.acquire` for the
hardware part of a Z-sweep, :mod:`service.pipeline` for processing and result files) and keeps their records in
:mod:`service.store` (SQLite, WAL); :mod:`service.client` is the Python client. The HTTP models live in
:mod:`api_schemas`. See docs/api.md.
"""
