"""Direct control of the head: status, stage, light, camera snapshot, reconnection, software stop."""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Annotated, Iterator

import cv2
from fastapi import APIRouter, BackgroundTasks, Body, Depends, Query
from fastapi.responses import Response

from api_schemas import EmergencyStop, InstrumentStatus, LightSet, StageMove
from api_schemas.common import error_responses
from drivers.instrument import Instrument
from service.auth import require_role
from service.deps import Service, admin, operator, service, viewer
from service.errors import ApiError
from service.limits import check_camera_settings
from service.store import KeyRecord

router = APIRouter(prefix="/instrument", tags=["instrument"])
config_router = APIRouter(tags=["configuration"])
_DIRECT = error_responses(401, 403, 409, 422, 502, 503, 504)
_STOP_THREAD = ThreadPoolExecutor(max_workers=1, thread_name_prefix="omm3d-stop")
DIRECT_OWNER = "api"
"""The hardware's owner during a direct command (jobs own it under their id)."""
DIRECT_QUEUE_S = 5.0
"""Longest wait of a direct command for another one to finish: a live-view frame or a move of a few 100 µm."""


def status_of(instrument: Instrument) -> InstrumentStatus:
    return InstrumentStatus(**instrument.status().as_dict(), px_um=instrument.config.optics.px_um,
                            simulated=instrument.simulator is not None,
                            optics_kind=instrument.config.optics.kind)


def _direct_wait_s(instrument: Instrument) -> float:
    # Free counts as "a direct command may be taking it": refusing then lost races between two direct commands.
    return DIRECT_QUEUE_S if instrument.owner in (None, DIRECT_OWNER) else 0.0


@contextmanager
def _direct(instrument: Instrument) -> Iterator[Instrument]:
    """Hold the hardware for one direct command: 409 while a job owns it, 503 while the emergency stop is latched.

    Direct commands queue behind each other for up to :data:`DIRECT_QUEUE_S` (a dashboard's live view takes a frame
    every second or so; a jog must not fail because it arrived during one); a job's hold is refused at once (a job
    that takes the hardware in the instant between the look and the wait is refused after the wait).
    The light and stage stay as the command leaves them (``safe_on_exit=False``): the operator has just set them.
    """
    with instrument.session(DIRECT_OWNER, _direct_wait_s(instrument), safe_on_exit=False) as head:
        yield head


@router.get("", response_model=InstrumentStatus, summary="Status of the head",
            responses=error_responses(401))
def get_status(_: KeyRecord = Depends(viewer), svc: Service = Depends(service)) -> InstrumentStatus:
    return status_of(svc.instrument)


@router.post("/stage/move", response_model=InstrumentStatus, summary="Move the stage and wait until settled",
             responses=_DIRECT)
def move(body: StageMove, _: KeyRecord = Depends(operator), svc: Service = Depends(service)) -> InstrumentStatus:
    with _direct(svc.instrument) as head:
        stage = head.stage
        low, high = stage.travel_um()
        if not low <= body.z_um <= high:
            raise ApiError(422, f"{body.z_um:g} µm is outside the stage's travel {low:g}..{high:g} µm", field="z_um")
        if not stage.is_referenced():
            raise ApiError(409, "the stage is not referenced: POST /api/v1/instrument/stage/home first",
                           field="z_um")
        started = head.start_move(body.z_um)
        stage.wait_on_target(body.timeout_s or started.timeout_s)
    return status_of(svc.instrument)


@router.post("/stage/home", response_model=InstrumentStatus, summary="Reference the stage", responses=_DIRECT)
def home(_: KeyRecord = Depends(operator), svc: Service = Depends(service)) -> InstrumentStatus:
    with _direct(svc.instrument) as head:
        head.stage.home(timeout_s=head.config.stage.home_timeout_s)
    return status_of(svc.instrument)


@router.post("/light", response_model=InstrumentStatus, summary="Set the LED channels", responses=_DIRECT)
def light(body: LightSet, _: KeyRecord = Depends(operator), svc: Service = Depends(service)) -> InstrumentStatus:
    with _direct(svc.instrument) as head:
        unknown = sorted(set(body.channels) - set(head.light.channels()))
        if unknown:
            raise ApiError(422, f"unknown channel(s) {unknown}; this light has {list(head.light.channels())}",
                           field="channels")
        head.light.apply(body.channels)
    return status_of(svc.instrument)


@router.get("/camera/snapshot", summary="One camera frame as PNG",
            responses={200: {"content": {"image/png": {}}, "description": "Mono8 or 16-bit grey PNG."}, **_DIRECT})
def snapshot(
    exposure_us: Annotated[float | None, Query(gt=0, description="Set the exposure first, µs (operator).")] = None,
    gain_db: Annotated[float | None, Query(ge=0, description="Set the gain first, dB (operator).")] = None,
    key: KeyRecord = Depends(viewer),
    svc: Service = Depends(service),
) -> Response:
    if exposure_us is not None or gain_db is not None:
        require_role(key, "operator")
        check_camera_settings(svc.instrument.camera, exposure_us=exposure_us, gain_db=gain_db)
    with _direct(svc.instrument) as head:
        try:
            settings = head.camera.configure(exposure_us=exposure_us, gain_db=gain_db)
        except ValueError as exc:  # a camera that knows its ranges only from its nodes names the field
            field, _, message = str(exc).partition(": ")
            raise ApiError(422, message, field=field) from None
        frame = head.camera.grab(1, timeout_s=head.config.camera.timeout_s + settings.exposure_us * 1e-6)[0]
    ok, png = cv2.imencode(".png", frame.image)
    if not ok:
        raise ApiError(500, "the frame could not be encoded as PNG")
    return Response(png.tobytes(), media_type="image/png",
                    headers={"X-Frame-Id": str(frame.frame_id), "X-Exposure-Us": f"{frame.exposure_us:g}"})


@router.post("/reconnect", response_model=InstrumentStatus, summary="Reconnect the lost camera, stage and light",
             responses=error_responses(401, 403, 409, 502, 504))
def reconnect(key: KeyRecord = Depends(operator), svc: Service = Depends(service)) -> InstrumentStatus:
    """Open the link to every device whose link was lost again, now, and repeat its handshake (the camera gets the
    settings it had back; a status read also tries, at most every few seconds; a job or command tries when it
    starts). 502 naming the devices still lost, with why; 409 while a job holds the hardware. Nothing moves: a
    controller that was restarted reports the stage unreferenced until it is homed (a Z-sweep homes it, with a
    warning)."""
    still_lost = svc.instrument.reconnect(DIRECT_OWNER, _direct_wait_s(svc.instrument))
    svc.store.record(key.id, "instrument.reconnected", None,
                     f"still lost: {', '.join(still_lost)}" if still_lost else "every device connected")
    if still_lost:
        raise ApiError(502, "; ".join(str(exc) for exc in still_lost.values()))
    return status_of(svc.instrument)


@router.post("/stop", response_model=InstrumentStatus, summary="Software stop (not a hard-wired emergency stop)",
             responses=error_responses(401, 403))
async def stop(background: BackgroundTasks, body: Annotated[EmergencyStop | None, Body()] = None,
               key: KeyRecord = Depends(operator), svc: Service = Depends(service)) -> InstrumentStatus:
    """A **software** stop: stops the stage, switches the light off and aborts acquisition at once, also while a
    job runs (that job fails with the reason). Latches: hardware jobs stay queued and direct commands answer 503
    until `reset`. It runs on a thread of its own, never waiting for the worker threads other requests hold; it
    is no substitute for the machine's hard-wired emergency stop (IEC 60204-1, ISO 13850; docs/security.md)."""
    reason = (body or EmergencyStop()).reason

    def stop_now() -> InstrumentStatus:
        svc.instrument.emergency_stop(reason)
        return status_of(svc.instrument)

    # The audit line after the answer: the stop never waits for the database's write lock.
    background.add_task(svc.store.record, key.id, "instrument.stopped", None, reason)

    return await asyncio.get_running_loop().run_in_executor(_STOP_THREAD, stop_now)


@router.post("/reset", response_model=InstrumentStatus, summary="Release the emergency stop",
             responses=error_responses(401, 403))
def reset(key: KeyRecord = Depends(operator), svc: Service = Depends(service)) -> InstrumentStatus:
    svc.instrument.reset()
    svc.store.record(key.id, "instrument.reset")
    svc.queue.wake()
    return status_of(svc.instrument)


@config_router.get("/config", summary="The instrument configuration in force", responses=error_responses(401, 403))
def configuration(_: KeyRecord = Depends(admin), svc: Service = Depends(service)) -> dict:
    return svc.instrument.config.model_dump(mode="json")
