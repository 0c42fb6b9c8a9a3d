"""A small Python client of the omm3d HTTP API (used by the CLI, the tests, and integrators' scripts).

>>> from service.client import Client
>>> with Client("http://127.0.0.1:8000", key="omm3d_...") as omm:               # doctest: +SKIP
...     job = omm.submit({"kind": "zsweep", "z_um": {"start": 0, "stop": 200, "step": 6}, "outputs": ["sff"]})
...     job = omm.wait(job.id, on_event=lambda e: print(e.progress.fraction))
...     omm.download(job.id, "depth.tiff", "out/depth.tiff")

Submissions carry an ``Idempotency-Key`` (a fresh UUID unless given), and a submission whose answer is lost to a
network error is retried with the same key, so it never starts a second measurement.
"""

from __future__ import annotations

import hashlib
import json
import time
import uuid
from pathlib import Path
from typing import Callable, Iterator

import httpx
from pydantic import BaseModel, TypeAdapter

from api_schemas import ApiKey, InstrumentStatus, Job, JobEvent, JobPage, JobSpec, NewApiKey, ResultList, Upload
from api_schemas.evaluation import JobEvaluation, JobEvaluationCreate, JobEvaluationList
from api_schemas.programs import Program, ProgramCreate, ProgramDefinition, ProgramList, ProgramRun

_SPEC = TypeAdapter(JobSpec)


class ApiError(Exception):
    """The service answered with an error status; ``detail`` is its one-line reason, ``errors`` the fields."""

    def __init__(self, status: int, detail: str, errors: list[dict] | None = None) -> None:
        self.status = status
        self.detail = detail
        self.errors = errors or []
        super().__init__(f"HTTP {status}: {detail}")


class Client:
    """Client of one omm3d service.

    Parameters
    ----------
    base_url
        ``http://host:port`` of the service.
    key
        An API key (sent as ``Authorization: Bearer``).
    timeout_s
        Timeout of each request (an SSE stream waits at most this long between two events; the service sends a
        keep-alive every 15 s).
    retries
        How often a submission is retried after a network error.
    """

    def __init__(self, base_url: str, key: str, *, timeout_s: float = 30.0, retries: int = 3) -> None:
        self._http = httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout_s,
                                  headers={"Authorization": f"Bearer {key}"})
        self.retries = retries

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- plumbing --------------------------------------------------------------------------------------------
    def request(self, method: str, path: str, **kwargs) -> httpx.Response:
        response = self._http.request(method, f"/api/v1{path}", **kwargs)
        _raise_for(response)
        return response

    def _model(self, model: type[BaseModel], method: str, path: str, **kwargs):
        return model.model_validate(self.request(method, path, **kwargs).json())

    # -- jobs ------------------------------------------------------------------------------------------------
    def submit(self, spec: dict | BaseModel, *, idempotency_key: str | None = None) -> Job:
        """Submit a job (validated here first, so a bad spec fails before it reaches the service)."""
        model = _SPEC.validate_python(spec.model_dump() if isinstance(spec, BaseModel) else spec)
        return self._submit("/jobs", model, idempotency_key)

    def _submit(self, path: str, model: BaseModel, idempotency_key: str | None) -> Job:
        """POST a job-making request, retried with one ``Idempotency-Key`` after network errors."""
        key = idempotency_key or str(uuid.uuid4())
        body = model.model_dump(mode="json", exclude_unset=True)
        for attempt in range(self.retries):
            try:
                return self._model(Job, "POST", path, json=body, headers={"Idempotency-Key": key})
            except httpx.TransportError:
                time.sleep(0.5 * (attempt + 1))
        return self._model(Job, "POST", path, json=body, headers={"Idempotency-Key": key})

    def job(self, job_id: str) -> Job:
        return self._model(Job, "GET", f"/jobs/{job_id}")

    def jobs(self, *, state: list[str] | None = None, kind: str | None = None, program: str | None = None,
             limit: int = 50, offset: int = 0) -> JobPage:
        params: dict = {"limit": limit, "offset": offset, "state": state or []}
        for name, value in (("kind", kind), ("program", program)):
            if value:
                params[name] = value
        return self._model(JobPage, "GET", "/jobs", params=params)

    def cancel(self, job_id: str) -> Job:
        return self._model(Job, "POST", f"/jobs/{job_id}/cancel")

    def events(self, job_id: str) -> Iterator[JobEvent]:
        """The job's Server-Sent Events, from its current state until it finishes."""
        with self._http.stream("GET", f"/api/v1/jobs/{job_id}/events") as response:
            if response.status_code >= 400:
                response.read()
                _raise_for(response)
            data: list[str] = []
            for line in response.iter_lines():
                if line.startswith("data:"):
                    data.append(line[5:].strip())
                elif not line and data:
                    yield JobEvent.model_validate_json("\n".join(data))
                    data = []

    def wait(self, job_id: str, *, on_event: Callable[[JobEvent], None] | None = None) -> Job:
        """Follow the job's events until it finishes; returns the finished job."""
        for event in self.events(job_id):
            if on_event is not None:
                on_event(event)
        return self.job(job_id)

    def run(self, spec: dict | BaseModel, out_dir: str | Path | None = None, *,
            on_event: Callable[[JobEvent], None] | None = None) -> Job:
        """Submit, follow until finished, and (if it succeeded and ``out_dir`` is given) download every result.

        What ``omm3d measure`` and ``omm3d process`` do; raises :class:`ApiError` if the job did not succeed.
        """
        job = self.wait(self.submit(spec).id, on_event=on_event)
        if job.state != "succeeded":
            raise ApiError(409, f"job {job.id} {job.state.value}: {job.error}")
        if out_dir is not None:
            self.download_all(job.id, out_dir)
        return job

    def results(self, job_id: str) -> ResultList:
        return self._model(ResultList, "GET", f"/jobs/{job_id}/results")

    def download(self, job_id: str, name: str, dest: str | Path) -> Path:
        """Download one result to ``dest`` and check it against the listed SHA-256."""
        listed = {r.name: r for r in self.results(job_id).items}
        if name not in listed:
            raise ApiError(404, f"job {job_id} has no result {name!r}")
        dest = Path(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        digest = hashlib.sha256()
        tmp = dest.with_name(f".{dest.name}.part")
        with self._http.stream("GET", f"/api/v1/jobs/{job_id}/results/{name}") as response:
            if response.status_code >= 400:
                response.read()
                _raise_for(response)
            with tmp.open("wb") as out:
                for chunk in response.iter_bytes():
                    digest.update(chunk)
                    out.write(chunk)
        if digest.hexdigest() != listed[name].sha256:
            tmp.unlink()
            raise ApiError(502, f"{name}: downloaded file does not match its SHA-256")
        tmp.replace(dest)
        return dest

    def download_all(self, job_id: str, out_dir: str | Path) -> list[Path]:
        return [self.download(job_id, r.name, Path(out_dir) / r.name) for r in self.results(job_id).items]

    def evaluate_job(self, job_id: str, evaluation: list[dict], *, tolerances: dict | None = None,
                     note: str = "") -> JobEvaluation:
        """Evaluate a finished job's height map again with ``evaluation`` steps (and ``tolerances``); the service
        keeps the result with the job."""
        body = JobEvaluationCreate.model_validate({"evaluation": evaluation, "tolerances": tolerances or {},
                                                   "note": note})
        return self._model(JobEvaluation, "POST", f"/jobs/{job_id}/evaluations", json=body.model_dump(mode="json"))

    def evaluations(self, job_id: str) -> list[JobEvaluation]:
        """The job's kept evaluations, oldest first."""
        return self._model(JobEvaluationList, "GET", f"/jobs/{job_id}/evaluations").items

    # -- programs --------------------------------------------------------------------------------------------
    def programs(self) -> ProgramList:
        """The current version of every program."""
        return self._model(ProgramList, "GET", "/programs")

    def program(self, name: str, version: int | None = None) -> Program:
        """A program's current version, or version ``version``."""
        path = f"/programs/{name}" if version is None else f"/programs/{name}/versions/{version}"
        return self._model(Program, "GET", path)

    def program_versions(self, name: str) -> ProgramList:
        return self._model(ProgramList, "GET", f"/programs/{name}/versions")

    def create_program(self, name: str, definition: dict | ProgramDefinition) -> Program:
        """Create a program (admin); its first version."""
        body = ProgramCreate.model_validate({**_plain(definition), "name": name})
        return self._model(Program, "POST", "/programs", json=body.model_dump(mode="json", exclude_unset=True))

    def put_program(self, name: str, definition: dict | ProgramDefinition) -> Program:
        """Change (or create) a program (admin): a new version unless the definition is the current one's."""
        body = ProgramDefinition.model_validate(_plain(definition))
        return self._model(Program, "PUT", f"/programs/{name}", json=body.model_dump(mode="json",
                                                                                     exclude_unset=True))

    def run_program(self, name: str, serial: str, *, part_id: str | None = None, context: dict | None = None,
                    version: int | None = None, upload: str | None = None, z_um: dict | list | None = None,
                    px_um: float | None = None, idempotency_key: str | None = None) -> Job:
        """Queue a run of program ``name`` on the part ``serial``; follow it with :meth:`wait`, whose job then
        carries ``verdict`` and ``characteristics``."""
        fields = {"part_id": part_id, "context": context, "version": version, "upload": upload, "z_um": z_um,
                  "px_um": px_um}
        run = ProgramRun.model_validate({"serial": serial, **{k: v for k, v in fields.items() if v is not None}})
        return self._submit(f"/programs/{name}/runs", run, idempotency_key)

    # -- uploads ---------------------------------------------------------------------------------------------
    def upload(self, path: str | Path) -> Upload:
        path = Path(path)
        with path.open("rb") as handle:
            return self._model(Upload, "POST", "/uploads", files={"file": (path.name, handle)})

    # -- instrument ------------------------------------------------------------------------------------------
    def instrument(self) -> InstrumentStatus:
        return self._model(InstrumentStatus, "GET", "/instrument")

    def move_stage(self, z_um: float) -> InstrumentStatus:
        return self._model(InstrumentStatus, "POST", "/instrument/stage/move", json={"z_um": z_um})

    def home_stage(self) -> InstrumentStatus:
        return self._model(InstrumentStatus, "POST", "/instrument/stage/home")

    def set_light(self, channels: dict[str, float]) -> InstrumentStatus:
        return self._model(InstrumentStatus, "POST", "/instrument/light", json={"channels": channels})

    def snapshot(self, **settings: float) -> bytes:
        return self.request("GET", "/instrument/camera/snapshot", params=settings).content

    def emergency_stop(self, reason: str = "emergency stop from the client") -> InstrumentStatus:
        return self._model(InstrumentStatus, "POST", "/instrument/stop", json={"reason": reason})

    def reset(self) -> InstrumentStatus:
        return self._model(InstrumentStatus, "POST", "/instrument/reset")

    # -- keys ------------------------------------------------------------------------------------------------
    def create_key(self, role: str, label: str = "") -> NewApiKey:
        return self._model(NewApiKey, "POST", "/keys", json={"role": role, "label": label})

    def me(self) -> ApiKey:
        """The key this client uses: its id and role."""
        return self._model(ApiKey, "GET", "/keys/me")

    def keys(self) -> list[ApiKey]:
        return [ApiKey.model_validate(k) for k in self.request("GET", "/keys").json()]

    def revoke_key(self, key_id: str) -> None:
        self.request("DELETE", f"/keys/{key_id}")


def _plain(value: dict | BaseModel) -> dict:
    return value.model_dump(mode="json", exclude_unset=True) if isinstance(value, BaseModel) else dict(value)


def _raise_for(response: httpx.Response) -> None:
    if response.status_code < 400:
        return
    try:
        body = response.json()
        detail, errors = str(body.get("detail", response.reason_phrase)), body.get("errors", [])
    except (json.JSONDecodeError, AttributeError):
        detail, errors = response.text or response.reason_phrase, []
    raise ApiError(response.status_code, detail, errors)
