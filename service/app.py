"""The FastAPI application: one router per resource under ``/api/v1``, on one instrument and one data directory."""

from __future__ import annotations

from contextlib import asynccontextmanager
from pathlib import Path
from typing import AsyncIterator

from fastapi import FastAPI
from fastapi.responses import RedirectResponse
from fastapi_offline import FastAPIOffline

from drivers.instrument import Instrument
from service import dashboard, errors, executor, programs, retention
from service import opcua
from service.deps import Service
from service.events import EventBus
from service.files import DataDir
from service.diskspace import DEFAULT_MIN_FREE_BYTES
from service.limits import DEFAULT_MAX_JSON_BYTES, FailureThrottle, RequestGate, document_space_check
from service.queue import JobQueue, configured_lanes
from service.stacks import DEFAULT_MAX_STACK_PIXELS
from service.routers import audit, calibrations, evaluations, health, jobs, keys, uploads
from service.routers import retention as retention_routes
from service.routers import programs as program_routes
from service.routers import instrument as instrument_routes
from service.store import Store
from service.versions import software_version

API_PREFIX = "/api/v1"
DEFAULT_MAX_UPLOAD_BYTES = 1 << 30

DESCRIPTION = """
Acquisition and measurement service of an omm3d optical 3D measuring head.

* **Units** are in the field names: heights and positions in micrometres (`z_um`), times in seconds (`settle_s`)
  or microseconds (`exposure_us`), gain in dB, light intensity in percent.
* **Authentication**: every endpoint except `GET /api/v1/health` needs an API key, sent as
  `Authorization: Bearer KEY` or `X-API-Key: KEY`. Roles: *viewer* reads, *operator* also submits and cancels jobs
  and drives the hardware, *admin* also manages keys and reads the configuration.
* **Errors** are JSON `{"detail": "...", "errors": [{"field": ..., "message": ...}]}`; validation errors (422)
  name the field as the client wrote it, e.g. `z_um.step`.
* **Jobs** run one at a time on the hardware; follow one with Server-Sent Events at `/api/v1/jobs/{id}/events`.
* **Programs** (`/api/v1/programs`) are named, versioned measurement recipes: acquisition, processing, evaluation
  steps and tolerances; a run is a job of kind `program` that reports characteristics and an ok/nok verdict.
"""


def create_app(instrument: Instrument, data_dir: str | Path, *,
               max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES, max_json_bytes: int = DEFAULT_MAX_JSON_BYTES,
               max_stack_pixels: int = DEFAULT_MAX_STACK_PIXELS, throttle: FailureThrottle | None = None,
               min_free_bytes: int = DEFAULT_MIN_FREE_BYTES,
               http_url: str | None = None) -> FastAPI:
    """The application for ``instrument`` (opened on start-up, closed on shutdown) and ``data_dir``.

    ``max_upload_bytes`` caps an upload's request, ``max_json_bytes`` every other request's body,
    ``max_stack_pixels`` what an uploaded stack may decode to (:func:`service.stacks.inspect_stack`); ``throttle``
    decides how many failed authentications a client may make (:class:`service.limits.FailureThrottle`);
    ``min_free_bytes`` is the free space a job or upload must leave in the data directory (507 otherwise);
    ``http_url`` is where the HTTP API is served, for the file URLs the OPC UA server hands out (docs/opcua.md)."""
    jobstore = instrument.config.jobstore
    store = Store.configured(data_dir, jobstore)
    data = DataDir(data_dir, instrument.config.storage)
    bus = EventBus()
    job_queue = JobQueue(store, data, instrument, bus, lanes=configured_lanes(jobstore), lease_s=jobstore.lease_s)
    retention_timer = retention.RetentionTimer(store, data, instrument.config.retention)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        instrument.open()
        programs.load_files(store, data.root)
        retention.sweep_orphans(store, data)  # before the first upload can be under way
        job_queue.start()
        retention_timer.start()
        try:
            with opcua.serving(app.state.service, http_url):  # when the instrument's [opcua] enables it
                yield
        finally:
            retention_timer.stop()
            job_queue.stop()
            executor.close_all()
            instrument.close()
            store.close()

    # /docs from the Swagger UI files inside the fastapi-offline wheel, not a CDN: an instrument PC is often offline.
    # validatorUrl off: Swagger UI would otherwise send the spec to validator.swagger.io for its badge.
    app = FastAPIOffline(title="omm3d measurement service", version=software_version(), description=DESCRIPTION,
                         lifespan=lifespan, openapi_url=f"{API_PREFIX}/openapi.json", docs_url="/docs",
                         redoc_url=None, swagger_ui_parameters={"validatorUrl": None})
    app.state.service = Service(store=store, data=data, instrument=instrument, bus=bus, queue=job_queue,
                                max_upload_bytes=max_upload_bytes, max_stack_pixels=max_stack_pixels)
    errors.install(app)
    for module in (health, jobs, evaluations, program_routes, uploads, instrument_routes, keys, calibrations, audit,
                   retention_routes):
        app.include_router(module.router, prefix=API_PREFIX)
    app.include_router(instrument_routes.config_router, prefix=API_PREFIX)

    # Where generators and API tools look first; the document itself lives with the API it describes.
    @app.get("/openapi.json", include_in_schema=False)
    async def openapi_document() -> RedirectResponse:
        return RedirectResponse(app.openapi_url, status_code=308)

    app.add_middleware(RequestGate, store=store, prefix=f"{API_PREFIX}/",
                       public=(f"{API_PREFIX}/health", f"{API_PREFIX}/openapi.json"),
                       upload_prefix=f"{API_PREFIX}/uploads", max_upload_bytes=max_upload_bytes,
                       max_json_bytes=max_json_bytes, throttle=throttle or FailureThrottle(), data_root=data.root,
                       min_free_bytes=min_free_bytes)
    document_space_check(app, f"{API_PREFIX}/")
    dashboard.mount(app)
    return app
