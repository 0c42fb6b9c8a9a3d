"""Evaluations of a job's height map: the one place where steps and tolerances meet a height map in the service.

A program run evaluates its measurement as it finishes (:mod:`service.kinds.program`); a finished job's height
map can be evaluated again later, with other steps or tolerances, by ``POST /api/v1/jobs/{id}/evaluations`` — the
dashboard saves its step measurement that way. Each such evaluation is a row of the job store
(:meth:`service.store.Store.add_evaluation`), numbered 1, 2 ... within its job in the order they were made, never
changed afterwards, each naming who made it and when. With a shared job store (``[jobstore] url`` on PostgreSQL)
every instance lists the same evaluations under the same numbers, whichever instance saved them; they go with the
job's record when it is deleted. (The releases before schema version 6 kept them as files,
``DATA_DIR/jobs/ID/evaluations/0001.json`` ...; each instance moves its own into the store at its first start,
:func:`service.store.schema.evaluations_from_files`.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import tifffile

from api_schemas.evaluation import EvaluationStep, Tolerance
from processing.evaluation import evaluate, judge
from processing.x3p import X3pSurface, read_x3p
from service import storage
from service.files import DataDir
from service.pipeline import HeightMap
from service.store import EvaluationRecord, Store, utc

HEIGHT_MAP_FILE = "depth.x3p"
UNCERTAINTY_FILE = "uncertainty.tiff"
MAX_EVALUATIONS = 9999
"""A job's saved evaluations are numbered 1 to this (four digits, as the files of the releases before kept them)."""


@dataclass(frozen=True)
class Outcome:
    """Characteristics with their verdicts, the overall verdict, and the steps and tolerances as evaluated."""

    characteristics: list[dict]
    verdict: str
    steps: list[dict]
    tolerances: dict[str, dict]


def evaluate_height_map(height_map: HeightMap, steps: Sequence[EvaluationStep],
                        tolerances: Mapping[str, Tolerance]) -> Outcome:
    """Run ``steps`` on ``height_map`` and judge them against ``tolerances``; a step that cannot run on this map
    (a region outside it) raises ``ValueError`` naming the step."""
    plain_steps = [step.model_dump(mode="json", exclude_none=True) for step in steps]
    plain_tolerances = {name: tol.model_dump(mode="json") for name, tol in tolerances.items()}
    measured = evaluate(height_map.depth_um, height_map.px_um, plain_steps, uncertainty_um=height_map.uncertainty_um)
    characteristics, verdict = judge(measured, plain_tolerances)
    return Outcome(characteristics, verdict, plain_steps, plain_tolerances)


def summary(height_map: HeightMap) -> dict:
    """What an evaluation was made on, for its record."""
    return {"shape": list(height_map.depth_um.shape), "px_um": height_map.px_um,
            "valid_points": int(np.isfinite(height_map.depth_um).sum()),
            "uncertainty": "per point, from the focus curves" if height_map.uncertainty_um is not None
            else "none per point: uncertainties from the fits' residuals"}


def square_pixels(surface: X3pSurface, uncertainty_um: np.ndarray | None = None) -> HeightMap:
    """An X3P surface as a height map; ``ValueError`` if its spacing differs along x and y."""
    if not math.isclose(surface.px_um, surface.py_um, rel_tol=1e-6):
        raise ValueError(f"the height map's spacing differs along x ({surface.px_um:g} µm) and y "
                         f"({surface.py_um:g} µm); the evaluation steps need square pixels")
    return HeightMap(surface.height_um, surface.px_um, uncertainty_um)


class NoHeightMap(ValueError):
    """The job has no height map to evaluate (it failed, is still running, or measured none)."""


def load_height_map(data: DataDir, job_id: str, recorded: Mapping[str, str]) -> HeightMap:
    """A finished job's height map as its result files keep it: ``depth.x3p`` (heights and spacing) and, where the
    method gave one, ``uncertainty.tiff``. ``recorded`` is the job's results index (name -> SHA-256): each file is
    checked against it, and taken from the object store when this instance has no (good) copy, as a download is
    (:func:`service.storage.local_copy`)."""
    if HEIGHT_MAP_FILE not in recorded:
        raise NoHeightMap(f"job {job_id} has no {HEIGHT_MAP_FILE} to evaluate")

    def result(name: str) -> Path:
        return storage.local_copy(data, f"{storage.job_prefix(job_id)}/results/{name}", recorded[name])

    uncertainty = result(UNCERTAINTY_FILE) if UNCERTAINTY_FILE in recorded else None
    return square_pixels(read_x3p(result(HEIGHT_MAP_FILE)),
                         None if uncertainty is None else tifffile.imread(uncertainty).astype(np.float64))


def save(store: Store, job_id: str, record: dict, created_by: str) -> dict | None:
    """Keep ``record`` as the job's next evaluation, made now by ``created_by``; returns the API's record of it (with
    its ``id``, 1, 2 ...), or ``None`` if the job is gone. :class:`service.store.TooManyEvaluations` (a
    ``ValueError``) once it keeps :data:`MAX_EVALUATIONS`."""
    saved = store.add_evaluation(job_id, record, created_by, most=MAX_EVALUATIONS)
    return None if saved is None else _api(saved)


def saved(store: Store, job_id: str) -> list[dict]:
    """The job's kept evaluations, oldest first."""
    return [_api(record) for record in store.evaluations(job_id)]


def saved_one(store: Store, job_id: str, number: int) -> dict | None:
    record = store.evaluation(job_id, number)
    return None if record is None else _api(record)


def _api(saved: EvaluationRecord) -> dict:
    """The fields of :class:`api_schemas.evaluation.JobEvaluation` but its ``url``."""
    return {"id": saved.number, "job": saved.job_id, **saved.record, "created_at": utc(saved.created_at),
            "created_by": saved.created_by}
