"""A finished job's height map evaluated again, with steps and tolerances of the caller's (the dashboard's saved
step measurement, a program's steps tried on an older part): kept with the job in the job store, who made it and
when, so every instance sharing the store lists it."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Response

from api_schemas import JobState
from api_schemas.common import error_responses
from api_schemas.evaluation import JobEvaluation, JobEvaluationCreate, JobEvaluationList
from service import evaluations, executor, storage
from service.deps import Service, operator, service, viewer
from service.errors import ApiError
from service.routers.jobs import LOCAL_COPY_BAD, STORE_FAILED, job_or_404
from service.store import KeyRecord, TooManyEvaluations

router = APIRouter(prefix="/jobs", tags=["evaluations"])


def _resource(record: dict) -> JobEvaluation:
    return JobEvaluation(**record, url=f"/api/v1/jobs/{record['job']}/evaluations/{record['id']}")


@router.post("/{job_id}/evaluations", status_code=201, response_model=JobEvaluation,
             summary="Evaluate a finished job's height map again and keep the result",
             responses={**error_responses(401, 403, 404, 409, 422, 503), **STORE_FAILED, **LOCAL_COPY_BAD})
def create_evaluation(job_id: str, body: JobEvaluationCreate, response: Response,
                      key: KeyRecord = Depends(operator), svc: Service = Depends(service)) -> JobEvaluation:
    """Runs `evaluation` on the job's `depth.x3p` (with `uncertainty.tiff` where the job has one) as a program
    run would, judges `tolerances` (the verdict is null without any), and keeps it in the job store under the
    job's next number (the same on every instance that shares the store). 409 when the job has not succeeded,
    measured no height map or keeps 9999 evaluations; 422 naming the step when a step cannot run on this map (a
    region outside it); 503 when the Dask cluster that processes (`[processing] address`) cannot run it."""
    job = job_or_404(svc, job_id)
    if job.state != JobState.succeeded.value:
        raise ApiError(409, f"job {job_id} has {job.state}, not succeeded: there is no height map to evaluate",
                       field="job_id")
    try:
        height_map = evaluations.load_height_map(svc.data, job_id,
                                                 {r.name: r.sha256 for r in svc.store.results(job_id)})
    except evaluations.NoHeightMap as exc:
        raise ApiError(409, str(exc), field="job_id") from None
    except storage.StorageError as exc:
        raise ApiError(500 if svc.data.storage.url is None else 502, str(exc), field="job_id") from None
    run = executor.request_runner(svc.instrument.config.processing, f"evaluation-{job_id}")
    try:
        outcome = run(evaluations.evaluate_height_map, height_map, body.evaluation, body.tolerances)
    except executor.ExecutorError as exc:
        raise ApiError(503, f"the evaluation could not run: {exc}") from None
    except ValueError as exc:
        # The evaluation names the step as its own argument does ("steps[0].measure: ..."); the request's is
        # `evaluation`.
        path, _, message = str(exc).partition(": ")
        if not (path.startswith("steps[") and message):
            path, message = "steps", str(exc)
        raise ApiError(422, message, field="evaluation" + path.removeprefix("steps")) from None
    try:
        record = evaluations.save(svc.store, job_id, {
            "note": body.note, "evaluation": outcome.steps, "tolerances": outcome.tolerances,
            "characteristics": outcome.characteristics, "verdict": outcome.verdict if body.tolerances else None,
            "height_map": evaluations.summary(height_map)}, f"{key.id} ({key.label})")
    except TooManyEvaluations as exc:
        raise ApiError(409, str(exc), field="job_id") from None
    if record is None:  # deleted while it was evaluated
        raise ApiError(404, f"no job {job_id!r}", field="job_id")
    response.headers["Location"] = f"/api/v1/jobs/{job_id}/evaluations/{record['id']}"
    return _resource(record)


@router.get("/{job_id}/evaluations", response_model=JobEvaluationList, summary="The job's kept evaluations",
            responses=error_responses(401, 404))
def list_evaluations(job_id: str, _: KeyRecord = Depends(viewer), svc: Service = Depends(service)
                     ) -> JobEvaluationList:
    job_or_404(svc, job_id)
    return JobEvaluationList(items=[_resource(r) for r in evaluations.saved(svc.store, job_id)])


@router.get("/{job_id}/evaluations/{number}", response_model=JobEvaluation, summary="One kept evaluation",
            responses=error_responses(401, 404, 422))
def get_evaluation(job_id: str, number: Annotated[int, Path(ge=1, le=evaluations.MAX_EVALUATIONS)],
                   _: KeyRecord = Depends(viewer), svc: Service = Depends(service)) -> JobEvaluation:
    job_or_404(svc, job_id)
    record = evaluations.saved_one(svc.store, job_id, number)
    if record is None:
        raise ApiError(404, f"job {job_id} has no evaluation {number}", field="number")
    return _resource(record)
