"""``program``: run a measurement program version on a part — its acquisition (or an uploaded stack) through that
kind, or an uploaded X3P height map as it is; then the evaluation steps on the height map and the tolerance
verdicts (:mod:`processing.evaluation`).

``characteristics.json`` and the job resource carry every characteristic and the overall verdict; a
characteristic that cannot be evaluated (too few valid points, NaN) is ``not_evaluable``, never ``ok``.
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import TYPE_CHECKING

from pydantic import BaseModel

from api_schemas.jobs import BurstSpec, ProcessSpec, ProgramSpec
from api_schemas.programs import ProgramDefinition
from processing.x3p import read_x3p
from service import executor
from service.errors import ApiError
from service.evaluations import evaluate_height_map, square_pixels, summary
from service.files import write_json
from service.kinds.common import Admitted, JobKind, prepare
from service.kinds.frames import BURST, SNAPSHOT
from service.kinds.offline import PROCESS
from service.kinds.zsweep import ZSWEEP
from service.pipeline import HeightMap, result_record
from service.stacks import HEIGHT_MAP_FORMATS
from service.store import ProgramRecord, ResultRecord, UploadRecord

if TYPE_CHECKING:
    from service.deps import Service
    from service.queue import JobContext, JobQueue

CHARACTERISTICS_FILE = "characteristics.json"
_ACQUIRING = {kind.name: kind for kind in (ZSWEEP, PROCESS, SNAPSHOT, BURST)}
"""The kinds a program's data come from: its acquisition's, or ``process`` for a run on an upload."""


def measurement(definition: ProgramDefinition, spec: ProgramSpec, upload: UploadRecord | None) -> BaseModel | None:
    """The job spec that gets the height map: the program's acquisition, or the uploaded stack processed with its
    processing options; ``None`` for an uploaded height map, which is evaluated as it is."""
    if spec.upload is None:
        return definition.acquisition
    if upload is not None and upload.format in HEIGHT_MAP_FORMATS:
        return None
    acquisition = definition.acquisition
    outputs = getattr(acquisition, "outputs", ["sff"])
    return ProcessSpec(upload=spec.upload, z_um=spec.z_um, px_um=spec.px_um, outputs=outputs,
                       processing=acquisition.processing)


def _check_height_map(spec: ProgramSpec, upload: UploadRecord) -> None:
    if spec.z_um is not None or spec.px_um is not None:
        raise ApiError(422, f"upload {upload.id} is a height map with its own heights and spacing; leave z_um and "
                            "px_um out", field="z_um" if spec.z_um is not None else "px_um")


def resolve(svc: "Service", spec: ProgramSpec) -> tuple[ProgramRecord, ProgramDefinition]:
    """The version ``spec`` names (the current one if unset); 422 naming ``program``/``version`` when there is no
    such program, 409 when ``sha256`` is given and is not that version's."""
    record = svc.store.program(spec.program, spec.version)
    if record is None:
        if svc.store.program(spec.program) is None:
            raise ApiError(422, f"no program {spec.program!r}", field="program")
        raise ApiError(422, f"program {spec.program} has no version {spec.version}", field="version")
    if spec.sha256 is not None and spec.sha256 != record.sha256:
        raise ApiError(409, f"program {spec.program} version {record.version} has sha256 {record.sha256}, not "
                            f"{spec.sha256}", field="sha256")
    return record, ProgramDefinition.model_validate(record.definition)


def check(svc: "Service", spec: ProgramSpec) -> None:
    """The version exists and its measurement is possible here: its acquisition's (or the upload's) checks, and
    a height map to evaluate."""
    _admit(svc, spec)


def _admit(svc: "Service", spec: ProgramSpec) -> Admitted:
    record, definition = resolve(svc, spec)
    upload = None if spec.upload is None else svc.store.upload(spec.upload)
    if spec.upload is not None and upload is None:
        raise ApiError(422, f"no upload {spec.upload!r}", field="upload")
    inner = measurement(definition, spec, upload)
    resolved = spec.model_copy(update={"version": record.version, "sha256": record.sha256})
    if inner is None:
        _check_height_map(spec, upload)
        return Admitted(resolved, "offline", record)
    if spec.upload is not None and spec.z_um is None:
        raise ApiError(422, "the heights of the uploaded stack's slices are needed", field="z_um")
    optics = svc.instrument.config.optics.kind
    if isinstance(inner, BurstSpec) and optics != "autostereoscopic":
        raise ApiError(422, f"a burst on {optics!r} optics gives a super-resolved image, no height map to evaluate",
                       field="program")
    try:
        _ACQUIRING[inner.kind].check(svc, inner)
    except ApiError as exc:
        # The upload's fields are the run's own; the acquisition's are the program's.
        if exc.field is not None and spec.upload is None:
            raise ApiError(exc.status, f"program {record.name} v{record.version}: {exc.message}",
                           field=f"acquisition.{exc.field}") from None
        raise
    return Admitted(resolved, _ACQUIRING[inner.kind].lane, record)


def run(queue: "JobQueue", context: "JobContext", spec: ProgramSpec) -> None:
    record = queue.store.program(spec.program, spec.version)
    definition = ProgramDefinition.model_validate(record.definition)
    upload = None if spec.upload is None else queue.store.upload(spec.upload)
    inner = measurement(definition, spec, upload)
    context.evaluate = lambda height_map: _evaluate(queue, context, record, definition, spec, height_map)
    if inner is not None:
        _ACQUIRING[inner.kind].run(queue, context, inner)
        return
    surface = read_x3p(queue.data.upload_stack(upload.id, upload.format))
    prepare(queue, context, surface.px_um)
    try:
        height_map = square_pixels(surface)
    except ValueError as exc:
        context.finish("failed", str(exc))
        return
    context.succeed([], height_map)


def _evaluate(queue: "JobQueue", context: "JobContext", record: ProgramRecord, definition: ProgramDefinition,
              spec: ProgramSpec, height_map: HeightMap | None) -> list[ResultRecord]:
    if height_map is None:
        raise ValueError("the measurement gave no height map")
    # Through the seam like the measurement's processing: on a cluster a worker evaluates (the map travels inline).
    outcome = executor.runner(queue, context)(evaluate_height_map, height_map, definition.evaluation,
                                              definition.tolerances)
    verdict = outcome.verdict
    evaluation = {"verdict": verdict, "characteristics": outcome.characteristics}
    results = queue.data.results(context.id)
    write_json(results / CHARACTERISTICS_FILE, {
        "job": context.id, **evaluation,
        "program": {"name": record.name, "version": record.version, "sha256": record.sha256},
        "part_id": spec.part_id, "serial": spec.serial, "context": spec.context,
        "evaluated_at": datetime.now(timezone.utc).isoformat(),
        "height_map": summary(height_map),
        "steps": outcome.steps, "tolerances": outcome.tolerances,
    })
    queue.store.set_evaluation(context.id, evaluation)
    return [result_record(results, context.id, CHARACTERISTICS_FILE,
                          f"Characteristics of program {record.name} v{record.version} on serial {spec.serial}: "
                          f"values, units, uncertainties, tolerances, verdicts ({verdict} overall).")]


class ProgramKind(JobKind):
    """Admitted with the version resolved (the job stores it and its hash) on its measurement's lane."""

    def admit(self, svc: "Service", spec: ProgramSpec) -> Admitted:
        return _admit(svc, spec)


PROGRAM = ProgramKind("program", check, run, lane=None)
