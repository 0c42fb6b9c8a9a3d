"""Evaluation steps of a measurement program, tolerances and characteristics.

The models mirror the plain dicts of :mod:`processing.evaluation.spec` field for field; names, choices and
defaults come from there (one source of truth), and every step is also run through the processing check, so a
program the API accepts is one the evaluation accepts. A step is a union discriminated on ``kind``; a region a
union discriminated on ``shape``. docs/evaluation.md describes each step and parameter.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal, Union

from pydantic import (AfterValidator, Field, StrictBool, ValidationError, ValidationInfo, field_validator,
                      model_validator)
from pydantic_core import InitErrorDetails, PydanticCustomError

from api_schemas.common import Model, SafeText
from processing.evaluation import areal, features, filters, form, profiles, regions, spec

RegionUnit = Literal[regions.REGION_UNITS]
_UNIT = Field(regions.DEFAULT_REGION_UNIT, description="Unit of the coordinates: `um` (µm from the first point's "
                                                        "centre) or `px` (columns, rows).")


class RectangleRegion(Model):
    """Points whose centres lie in `[x, x + width) x [y, y + height)`; x along columns, y along rows."""

    shape: Literal["rectangle"]
    unit: RegionUnit = _UNIT
    x: float = Field(description="Left edge.")
    y: float = Field(description="Top edge.")
    width: float = Field(gt=0, description="Extent along x.")
    height: float = Field(gt=0, description="Extent along y.")


class CircleRegion(Model):
    """Points whose centres lie within `radius` of `(cx, cy)`."""

    shape: Literal["circle"]
    unit: RegionUnit = _UNIT
    cx: float
    cy: float
    radius: float = Field(gt=0)


class PolygonRegion(Model):
    """Points whose centres lie inside the polygon (closed implicitly, even-odd rule)."""

    shape: Literal["polygon"]
    unit: RegionUnit = _UNIT
    points: list[tuple[float, float]] = Field(min_length=3, max_length=1000, description="Vertices `[x, y]`.")


def _processing_check(check, value: dict, prefix: tuple[str, ...], title: str) -> None:
    """Run a processing check; its error becomes a validation error at the offending field (so the API's 422
    names ``filter.l_lambda_um``, not the whole step)."""
    try:
        check(value)
    except spec.SpecError as exc:
        loc = exc.loc[len(prefix):] if exc.loc[:len(prefix)] == prefix else exc.loc
        raise ValidationError.from_exception_data(title, [InitErrorDetails(
            type=PydanticCustomError("value_error", "{message}", {"message": exc.message}), loc=loc,
            input=value)]) from None


Region = Annotated[Union[RectangleRegion, CircleRegion, PolygonRegion], Field(discriminator="shape")]


class Form(Model):
    """F-operator: the nominal form removed by least squares before the parameters."""

    kind: Literal[form.FORM_KINDS] = Field(form.DEFAULT_FORM, description="`none`, `plane`, `polynomial` (of "
                                                                          "`order`), `sphere`, `cylinder` (the "
                                                                          "last two also report `radius`).")
    order: int | None = Field(None, ge=0, le=form.MAX_POLYNOMIAL_ORDER,
                              description=f"Polynomial order (polynomial only; {spec.DEFAULT_POLYNOMIAL_ORDER} "
                                          f"if unset).")


class ProfileForm(Model):
    kind: Literal[profiles.PROFILE_FORMS] = Field(profiles.DEFAULT_PROFILE_FORM,
                                                  description="`line`: the least-squares line is removed.")


class Filter(Model):
    """ISO 16610-61 (areal) / 16610-21 (profile) Gaussian filters, 50 % transmission at the cutoff."""

    s_lambda_um: float | None = Field(None, gt=0, description="S-filter cutoff, µm: shorter wavelengths removed.")
    l_lambda_um: float | None = Field(None, gt=0, description="L-filter cutoff, µm: longer wavelengths removed.")
    edge: Literal[filters.EDGE_MODES] = Field(filters.DEFAULT_EDGE, description=(
        "`normalized`: the kernel is renormalised over the valid points at the border and at holes; `discard`: "
        "the points within half a cutoff of the border are left out."))


class _Step(Model):
    id: str = Field(pattern=spec.STEP_ID_PATTERN, description="Prefix of the step's characteristics "
                                                              "(`roughness` -> `roughness.Sa`).")
    min_valid_points: int = Field(spec.DEFAULT_MIN_VALID_POINTS, ge=1, description="Fewer valid points in the "
                                                                                   "region: not evaluable.")
    min_valid_fraction: float = Field(spec.DEFAULT_MIN_VALID_FRACTION, ge=0, le=1,
                                      description="A smaller valid fraction of the region: not evaluable.")

    @model_validator(mode="after")
    def _processing_accepts(self) -> "_Step":
        # The cross-field rules (cutoffs ordered, an order only for polynomials, ...) are processing's own.
        _processing_check(lambda step: spec.check_step(step, "step"), self.model_dump(), ("step",),
                          type(self).__name__)
        return self


class ArealStep(_Step):
    """ISO 25178-2 field parameters of the S-F (or S-L, with `filter.l_lambda_um`) surface of a region."""

    kind: Literal["areal"]
    region: Region | None = Field(None, description="Unset: the whole height map.")
    form: Form = Field(default_factory=Form)
    filter: Filter | None = Field(None, description="Unset: no filter (the S-F surface of the form removal).")
    parameters: list[Literal[areal.AREAL_PARAMETERS]] = Field(
        list(spec.DEFAULT_AREAL_PARAMETERS), max_length=spec.MAX_LIST, description="Field parameters to report.")
    smr_c_um: list[float] = Field([], max_length=spec.MAX_LIST, description="Heights c (µm above the mean) to "
                                                                           "report Smr(c), %, at.")
    smc_mr_pct: list[Annotated[float, Field(ge=0, le=100)]] = Field(
        [], max_length=spec.MAX_LIST, description="Material ratios (%) to report Smc(mr), µm, at.")
    acf_threshold: float = Field(areal.DEFAULT_ACF_THRESHOLD, gt=0, lt=1, description="s of Sal and Str.")


class StepHeightStep(_Step):
    """Separation of two levels fitted together (ISO 5436-1 type A): `measure - reference`, µm."""

    kind: Literal["step_height"]
    reference: Region
    measure: Region
    tilt: StrictBool = Field(spec.DEFAULT_TILT, description="Fit a common tilt of both levels.")


class FlatnessStep(_Step):
    """Flatness deviation FLTt and FLTq (ISO 12781-1) of a region."""

    kind: Literal["flatness"]
    region: Region | None = None
    method: Literal[features.FLATNESS_METHODS] = Field(features.DEFAULT_FLATNESS_METHOD,
                                                        description="Reference plane of FLTt.")


class DistanceStep(_Step):
    """Height (`dz`) and lateral distances (`dx`, `dy`, `dxy`) from a feature of region `a` to one of `b`."""

    kind: Literal["distance"]
    a: Region
    b: Region
    feature: Literal[features.FEATURES] = Field(features.DEFAULT_FEATURE, description=(
        "`centroid`: centroid and mean height of the region's valid points; `highest`/`lowest`: its extreme "
        "point."))


class ProfileStep(_Step):
    """A profile along a line, averaged across `width_um`, and its ISO 21920-2 parameters."""

    kind: Literal["profile"]
    start_um: tuple[float, float] = Field(description="Start `[x, y]`, µm.")
    end_um: tuple[float, float] = Field(description="End `[x, y]`, µm.")
    width_um: float = Field(spec.DEFAULT_WIDTH_UM, ge=0, description="Averaging width across the line, µm.")
    form: ProfileForm = Field(default_factory=ProfileForm)
    filter: Filter | None = None
    parameters: list[Literal[profiles.PROFILE_PARAMETERS]] = Field(
        list(profiles.DEFAULT_PROFILE_PARAMETERS), min_length=1, max_length=spec.MAX_LIST)
    sections: int = Field(profiles.DEFAULT_SECTIONS, ge=1, le=1000, description="Sections Rz is averaged over.")


EvaluationStep = Annotated[Union[ArealStep, StepHeightStep, FlatnessStep, DistanceStep, ProfileStep],
                           Field(discriminator="kind")]



def _unique_ids(steps: list) -> list:
    seen: set[str] = set()
    for step in steps:
        if step.id in seen:
            raise ValueError(f"step id {step.id!r} is used twice")
        seen.add(step.id)
    return steps


EvaluationSteps = Annotated[list[EvaluationStep], AfterValidator(_unique_ids),
                            Field(max_length=256, description="A program's evaluation steps, run in order; ids "
                                                              "unique.")]

Verdict = Literal[spec.VERDICTS]


class Tolerance(Model):
    """Limits of one characteristic; a missing limit is open. Limits are inclusive."""

    nominal: float | None = None
    lower: float | None = None
    upper: float | None = None
    unit: str = Field(min_length=1, description="Must be the characteristic's unit (`um`, `%`, `1`).")

    @model_validator(mode="after")
    def _limits(self) -> "Tolerance":
        _processing_check(lambda tol: spec.check_tolerances({"t": tol}), self.model_dump(), ("tolerances", "t"),
                          "Tolerance")
        return self


class Characteristic(Model):
    """One evaluated characteristic and, where a tolerance names it, its verdict."""

    name: str = Field(description="`<step id>.<parameter>`, e.g. `roughness.Sa`.")
    value: float | None = Field(description="None when not evaluable (`reason` says why).")
    unit: str
    uncertainty: float | None = Field(None, description="Standard uncertainty (1 sigma), where known.")
    valid_points: int = Field(ge=0)
    excluded_points: int = Field(ge=0, description="Points of the region left out as invalid.")
    settings: dict[str, Any] = Field(default_factory=dict, description="Region, form, filter and method used.")
    reason: str | None = None
    nominal: float | None = None
    lower: float | None = None
    upper: float | None = None
    verdict: Verdict | None = Field(None, description="None when no tolerance names the characteristic.")


class Evaluation(Model):
    """The characteristics of one height map and the overall verdict."""

    characteristics: list[Characteristic]
    verdict: Verdict


class EvaluationPlan(Model):
    """Evaluation steps and the tolerances that judge their characteristics."""

    evaluation: EvaluationSteps = Field(min_length=1, max_length=64,
                                        description="Evaluation steps on the height map, in order; ids unique.")
    tolerances: dict[str, Tolerance] = Field(
        default_factory=dict, description="Per characteristic name (`STEP_ID.NAME`, e.g. `pad.height`): nominal, "
                                          "limits, unit.")

    @field_validator("tolerances")
    @classmethod
    def _tolerances_name_steps(cls, value: dict[str, Tolerance], info: ValidationInfo) -> dict[str, Tolerance]:
        # A characteristic is named STEP_ID.NAME: a tolerance whose prefix is no step's id is a typo that would
        # only ever be judged not evaluable. (Whether the step makes NAME is the evaluation's to say, at run time.)
        steps = [step.id for step in info.data.get("evaluation") or ()]
        for name in value:
            if steps and name.split(".", 1)[0] not in steps:
                raise ValueError(f"{name!r} names no evaluation step: characteristics are STEP_ID.NAME and the "
                                 f"step ids are {', '.join(repr(s) for s in steps)}")
        return value


class JobEvaluationCreate(EvaluationPlan):
    """``POST /api/v1/jobs/{id}/evaluations``: evaluate a finished job's height map again, and keep the result."""

    note: SafeText = Field("", max_length=500,
                      description="Why, for people (\"step A/B from the dashboard\").")


class JobEvaluation(EvaluationPlan):
    """One kept evaluation of a job's height map."""

    id: int = Field(description="Number of the evaluation within its job, from 1.")
    job: str
    note: str
    created_at: datetime = Field(description="When it was made, UTC.")
    created_by: str = Field(description="The API key that made it: `KEY_ID (label)`.")
    characteristics: list[Characteristic]
    verdict: Verdict | None = Field(description="Overall verdict; None when no tolerance was given.")
    height_map: dict[str, Any] = Field(description="What was evaluated: shape, `px_um`, valid points, uncertainty.")
    url: str


class JobEvaluationList(Model):
    items: list[JobEvaluation]
