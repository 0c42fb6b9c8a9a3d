"""Jobs: submit, list, get, cancel, delete, follow (SSE), and their result files."""

from __future__ import annotations

import hashlib
import json
from typing import Annotated, AsyncIterator, Callable

from fastapi import APIRouter, Body, Depends, Header, Query, Request, Response
from fastapi.responses import FileResponse, StreamingResponse
from pydantic import BaseModel

from api_schemas import Job, JobPage, JobSpec, JobState, ResultFile, ResultList
from api_schemas.common import ErrorResponse, error_responses
from api_schemas.jobs import CaptureSettings, ProgramRef
from service import retention, storage
from service.deps import Service, admin, operator, service, viewer
from service.errors import ApiError
from service.files import safe_name
from service.kinds import KINDS
from service.limits import check_camera_settings
from service.store import JobRecord, KeyRecord, StillActive, utc

router = APIRouter(prefix="/jobs", tags=["jobs"])

STORE_FAILED = {502: {"model": ErrorResponse, "description": "The `[storage]` object store failed or holds a "
                                                            "wrong object: unreachable, the object missing, or its "
                                                            "bytes not matching the recorded SHA-256 (`detail` names "
                                                            "the store or the object)."}}
LOCAL_COPY_BAD = {500: {"model": ErrorResponse, "description": "The data directory's copy of a result does not "
                                                             "match its recorded SHA-256 and there is no object "
                                                             "store to take it from."}}
KEEPALIVE_S = 15.0
MAX_OFFSET = 2**31 - 1
"""Largest ``offset`` of a job list: SQLite overflows past 2**63 - 1, and no instrument keeps 2**31 jobs."""
_EXAMPLES = {
    "zsweep-range": {"summary": "Z-sweep over a range, dense and edge results",
                     "value": {"kind": "zsweep", "z_um": {"start": 0, "stop": 200, "step": 6}, "exposure_us": 2000,
                               "light": {"A": 40}, "outputs": ["sff", "eff"]}},
    "zsweep-list": {"summary": "Z-sweep at explicit heights",
                    "value": {"kind": "zsweep", "z_um": [0, 5, 10, 20, 40], "outputs": ["sff"]}},
    "process": {"summary": "Process an uploaded stack",
                "value": {"kind": "process", "upload": "u_3f2a9c1d0b7e", "z_um": [0, 6, 12, 18],
                          "outputs": ["sff", "eff"]}},
    "reprocess": {"summary": "Process a finished job's raw data again",
                  "value": {"kind": "reprocess", "job": "j_5d1c0a9e3b21", "processing": {"window_px": 5}}},
    "calibrate_mla": {"summary": "Calibrate the micro-lens array on a white target",
                      "value": {"kind": "calibrate_mla", "frames": 8, "light": {"A": 60}}},
    "snapshot": {"summary": "Light-field depth from one frame (needs an MLA calibration)",
                 "value": {"kind": "snapshot", "range_um": [-30, 90], "n_planes": 64}},
    "burst": {"summary": "Burst of 4 frames, registered and super-resolved x2",
              "value": {"kind": "burst", "frames": 4, "scale": 2, "method": "classical"}},
    "program": {"summary": "Run a measurement program on a part (as POST /api/v1/programs/{name}/runs)",
                "value": {"kind": "program", "program": "pyramid-top", "serial": "4711", "part_id": "PY-100",
                          "context": {"order": "A-1020"}}},
}


def job_resource(job: JobRecord) -> Job:
    base = f"/api/v1/jobs/{job.id}"
    program = None if job.program is None else ProgramRef(
        name=job.program, version=job.program_version, sha256=job.program_sha256, part_id=job.spec.get("part_id"),
        serial=job.spec["serial"], context=job.spec.get("context", {}),
        url=f"/api/v1/programs/{job.program}/versions/{job.program_version}")
    evaluation = job.evaluation or {}
    return Job(
        id=job.id, kind=job.kind, state=JobState(job.state), spec=job.spec, created_at=utc(job.created_at),
        started_at=utc(job.started_at), finished_at=utc(job.finished_at),
        progress=job.progress,
        error=job.error, warnings=job.warnings, submitted_by=job.submitted_by, program=program,
        verdict=evaluation.get("verdict"),
        characteristics=evaluation.get("characteristics", []), url=base, events_url=f"{base}/events",
        results_url=f"{base}/results",
    )


def job_or_404(svc: Service, job_id: str) -> JobRecord:
    job = svc.store.job(job_id)
    if job is None:
        raise ApiError(404, f"no job {job_id!r}", field="job_id")
    return job


def submit_job(svc: Service, spec: BaseModel, key: KeyRecord, idempotency_key: str | None,
               response: Response) -> Job:
    """Admit ``spec`` through its kind (:mod:`service.kinds`) and queue it; a repeat of an ``Idempotency-Key``
    with the same request returns the first job (the request as sent decides, before a program's version is
    resolved, so a retry finds its job even after the program changed)."""
    if isinstance(spec, CaptureSettings):
        check_camera_settings(svc.instrument.camera, exposure_us=spec.exposure_us, gain_db=spec.gain_db)
    admitted = KINDS[spec.kind].admit(svc, spec)
    idempotency = None
    if idempotency_key is not None:
        digest = hashlib.sha256(json.dumps(spec.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()
        idempotency = (key.id, idempotency_key, digest)
    job, created = svc.store.create_job(spec.kind, admitted.spec.model_dump(mode="json"), lane=admitted.lane,
                                        program=admitted.program, idempotency=idempotency, actor=key.id)
    if created:
        svc.queue.publish(job.id, "state")
        svc.queue.wake()
    else:
        response.headers["Idempotent-Replayed"] = "true"
    response.headers["Location"] = f"/api/v1/jobs/{job.id}"
    return job_resource(job)


IdempotencyKey = Annotated[str | None, Header(
    max_length=200, description="A retried POST with the same key and body returns the first job.")]


@router.post("", status_code=202, response_model=Job, summary="Submit a job",
             responses={**error_responses(401, 403, 409, 422), **STORE_FAILED})
def submit(
    response: Response,
    spec: Annotated[JobSpec, Body(openapi_examples=_EXAMPLES)],
    idempotency_key: IdempotencyKey = None,
    key: KeyRecord = Depends(operator),
    svc: Service = Depends(service),
) -> Job:
    """Queue a measurement (`zsweep`; `calibrate_mla`, `snapshot` and `burst` at one height), a processing job
    (`process`, `reprocess`) or a measurement program's run (`program`, as `POST /api/v1/programs/{name}/runs`).
    Answers 202 with the job; follow it at `events_url` or poll `url`."""
    return submit_job(svc, spec, key, idempotency_key, response)


@router.get("", response_model=JobPage, summary="List jobs, newest first", responses=error_responses(401, 422))
def list_jobs(
    request: Request,
    state: Annotated[list[JobState] | None, Query(description="Only these states (repeatable).")] = None,
    kind: Annotated[str | None, Query(description="Only this kind.")] = None,
    program: Annotated[str | None, Query(max_length=64, description="Only the runs of this program.")] = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
    _: KeyRecord = Depends(viewer),
    svc: Service = Depends(service),
) -> JobPage:
    jobs, total = svc.store.list_jobs([s.value for s in state or ()], kind, limit, offset, program)
    return JobPage(items=[job_resource(j) for j in jobs], total=total, limit=limit, offset=offset,
                   next=next_page(request, offset, limit, len(jobs), total))


def next_page(request: Request, offset: int, limit: int, count: int, total: int) -> str | None:
    """The URL of a listing's next page (this one's query with the next offset), or ``None`` after the last."""
    if offset + count >= total:
        return None
    following = request.url.include_query_params(offset=offset + limit)
    return f"{following.path}?{following.query}"


@router.get("/{job_id}", response_model=Job, summary="One job", responses=error_responses(401, 404))
def get_job(job_id: str, _: KeyRecord = Depends(viewer), svc: Service = Depends(service)) -> Job:
    return job_resource(job_or_404(svc, job_id))


@router.post("/{job_id}/cancel", status_code=202, response_model=Job, summary="Cancel a job",
             responses=error_responses(401, 403, 404, 409))
def cancel(job_id: str, key: KeyRecord = Depends(operator), svc: Service = Depends(service)) -> Job:
    """A queued job is cancelled at once; a running one stops at its next slice (its raw data is kept)."""
    job = job_or_404(svc, job_id)
    if JobState(job.state).finished:
        raise ApiError(409, f"job {job_id} has already {job.state}", field="job_id")
    job = svc.queue.cancel(job_id)
    svc.store.record(key.id, "job.cancelled", job_id, "asked to stop while running" if job.state == "running" else
                     "cancelled before it started")
    return job_resource(job)


@router.delete("/{job_id}", status_code=204, summary="Delete a finished job, its results and raw data",
               responses=error_responses(401, 403, 404, 409))
def delete_job(job_id: str, key: KeyRecord = Depends(admin), svc: Service = Depends(service)) -> Response:
    """The record, result files, raw frames and saved evaluations go; the audit trail keeps a `job.deleted`
    line. A queued or running job (cancel it first), or one a queued or running `reprocess` reads: 409."""
    return deleted(retention.delete_job, svc, job_id, key, "job")


def deleted(delete: Callable[..., int | None], svc: Service, ident: str, key: KeyRecord, what: str) -> Response:
    """204 once ``delete`` (:func:`service.retention.delete_job` or ``delete_upload``) removed ``ident``; 404 if
    there is none, 409 while a job needs it (the parameter ``{what}_id`` named)."""
    try:
        freed = delete(svc.store, svc.data, ident, key.id)
    except StillActive as exc:
        raise ApiError(409, str(exc), field=f"{what}_id") from None
    if freed is None:
        raise ApiError(404, f"no {what} {ident!r}", field=f"{what}_id")
    return Response(status_code=204)


def _sse(event: dict) -> str:
    data = {k: v for k, v in event.items() if k != "id"}
    return f"id: {event.get('id', 0)}\nevent: {event['type']}\ndata: {json.dumps(data)}\n\n"


@router.get("/{job_id}/events", summary="Follow a job as Server-Sent Events",
            responses={200: {"content": {"text/event-stream": {}},
                             "description": "`event: state|progress|warning`, `data:` a JobEvent as JSON. The "
                                            "first event is the job's current state; the stream ends after the "
                                            "event that reports a final state."},
                       **error_responses(401, 404)})
async def events(job_id: str, request: Request, _: KeyRecord = Depends(viewer),
                 svc: Service = Depends(service)) -> StreamingResponse:
    job_or_404(svc, job_id)
    subscription = svc.bus.subscribe(job_id)

    async def stream() -> AsyncIterator[str]:
        with subscription:
            job = svc.store.job(job_id)
            yield _sse({"type": "state", "job": job.id, "state": job.state, "message": job.error,
                        "progress": job.progress})
            if JobState(job.state).finished:
                return
            while not await request.is_disconnected():
                event = await subscription.get(KEEPALIVE_S)
                if event is None:
                    yield ": keep-alive\n\n"
                    continue
                yield _sse(event)
                if event["type"] == "state" and JobState(event["state"]).finished:
                    return

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@router.get("/{job_id}/results", response_model=ResultList, summary="The job's result files",
            responses=error_responses(401, 404))
def results(job_id: str, _: KeyRecord = Depends(viewer), svc: Service = Depends(service)) -> ResultList:
    job_or_404(svc, job_id)
    items = [ResultFile(name=r.name, media_type=r.media_type, size_bytes=r.size_bytes, sha256=r.sha256,
                        description=r.description, url=f"/api/v1/jobs/{job_id}/results/{r.name}")
             for r in svc.store.results(job_id)]
    return ResultList(job=job_id, items=items)


@router.get("/{job_id}/results/{name}", summary="Download one result file",
            responses={200: {"content": {"application/octet-stream": {}},
                             "description": "The file; `ETag` is its SHA-256, checked before it is sent."},
                       **error_responses(401, 404, 422), **STORE_FAILED, **LOCAL_COPY_BAD})
def download(job_id: str, name: str, _: KeyRecord = Depends(viewer), svc: Service = Depends(service)) -> FileResponse:
    job_or_404(svc, job_id)
    try:
        safe_name(name, what="name")
    except ValueError as exc:
        raise ApiError(422, str(exc).removeprefix("name: "), field="name") from None
    found = {r.name: r for r in svc.store.results(job_id)}.get(name)
    if found is None:
        raise ApiError(404, f"job {job_id} has no result {name!r}", field="name")
    # Checked before the first byte goes out, so a wrong file is an error answer, never a 200 with wrong bytes; a
    # file that is only in the store (another instance's job, or the local copy removed) is fetched first.
    try:
        path = storage.local_copy(svc.data, f"{storage.job_prefix(job_id)}/results/{name}", found.sha256)
    except storage.StorageError as exc:
        raise ApiError(500 if svc.data.storage.url is None else 502, str(exc), field="name") from None
    return FileResponse(path, media_type=found.media_type, filename=name, headers={"ETag": f'"{found.sha256}"'})
