"""Job specifications (a union discriminated on ``kind``) and the job resource.

A new kind (``burst``, ...) is one more model with its own ``kind`` literal added to :data:`JobSpec`; clients that
switch on ``kind`` keep working.
"""

from __future__ import annotations

import inspect
import math
from datetime import datetime
from enum import Enum
from typing import Annotated, Literal, Union

from pydantic import AfterValidator, Discriminator, Field, Tag, ValidationInfo, field_validator, model_validator

from api_schemas.common import Model, SafeText
from api_schemas.evaluation import Characteristic, Verdict
from processing.eff import edge_from_focus
from processing.sff import DEFAULT_MAX_UNCERTAINTY_STEPS, DEFAULTS as SFF_DEFAULTS

# Unset processing options take processing's defaults; the descriptions quote them from there, not from a copy.
_EFF_DEFAULTS = inspect.signature(edge_from_focus).parameters

MAX_SLICES = 1000
"""Most slices one job may acquire or process (a 768x576 Mono8 stack of that size is ~440 MB)."""
MIN_SLICES = 3
"""Fewest slices focus processing can work with (sub-step interpolation needs a neighbour either side)."""


class ZRange(Model):
    """Evenly spaced stage heights from ``start`` towards ``stop`` (inclusive when it falls on the grid)."""

    start: float = Field(description="First stage height, µm.", examples=[0.0])
    stop: float = Field(description="Last stage height, µm; below `start` sweeps downwards.", examples=[200.0])
    step: float = Field(gt=0, description="Distance between slices, µm (always positive).", examples=[6.0])

    @model_validator(mode="after")
    def _finite_and_bounded(self) -> "ZRange":
        for name in ("start", "stop", "step"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number of micrometres")
        count = self.count()
        if count < MIN_SLICES:
            raise ValueError(f"the range gives {count} slice(s); at least {MIN_SLICES} are needed")
        if count > MAX_SLICES:
            raise ValueError(f"the range gives {count} slices; at most {MAX_SLICES} are allowed")
        return self

    def count(self) -> int:
        # Counted before the positions are materialised: a 1 nm step over a metre must be refused, not allocated.
        steps = abs(self.stop - self.start) / self.step
        if not math.isfinite(steps):  # a subnormal step: int() of the infinite quotient would overflow
            raise ValueError(f"step {self.step!r} µm is too small for the range; at most {MAX_SLICES} slices "
                             "are allowed")
        return int(math.floor(steps + 1e-9)) + 1

    def positions(self) -> list[float]:
        sign = 1.0 if self.stop >= self.start else -1.0
        return [self.start + sign * i * self.step for i in range(self.count())]


def _z_shape(value: object) -> str:
    return "list" if isinstance(value, (list, tuple)) else "range"


def _check_z_list(value: ZRange | list[float]) -> ZRange | list[float]:
    if isinstance(value, ZRange):
        return value
    if not all(math.isfinite(z) for z in value):
        raise ValueError("every stage height must be a finite number of micrometres")
    if len(value) < MIN_SLICES:
        raise ValueError(f"{len(value)} slice(s) given; at least {MIN_SLICES} are needed")
    if len(value) > MAX_SLICES:
        raise ValueError(f"{len(value)} slices given; at most {MAX_SLICES} are allowed")
    steps = [b - a for a, b in zip(value, value[1:])]
    if not (all(d > 0 for d in steps) or all(d < 0 for d in steps)):
        raise ValueError("stage heights must be strictly increasing or strictly decreasing (no repeats)")
    return value


ZPositions = Annotated[
    Union[Annotated[ZRange, Tag("range")], Annotated[list[float], Tag("list")]],
    Discriminator(_z_shape),
    AfterValidator(_check_z_list),
    Field(description="Stage heights in µm: `{start, stop, step}` or an explicit, strictly monotonic list.",
          examples=[{"start": 0, "stop": 200, "step": 6}, [0, 5, 10, 20, 40]]),
]


def z_positions(z: ZRange | list[float]) -> list[float]:
    """The stage heights, µm, in acquisition order."""
    return z.positions() if isinstance(z, ZRange) else list(z)


Output = Literal["sff", "eff"]


class Region(Model):
    """A rectangle of the depth map, in pixels."""

    x: int = Field(ge=0, description="Left column, px.")
    y: int = Field(ge=0, description="Top row, px.")
    width: int = Field(gt=0, description="Width, px.")
    height: int = Field(gt=0, description="Height, px.")


class StepHeight(Model):
    """Step height ``measure - reference``: both levels fitted together with a common tilt (ISO 5436-1 type A);
    the regions must not overlap."""

    reference: Region = Field(description="Region on the reference level (e.g. the substrate).")
    measure: Region = Field(description="Region on the level to measure (e.g. the top of the step).")


class ProcessingOptions(Model):
    """How the stack becomes depth. Unset options take the defaults of :mod:`processing` (docs/processing.md:
    the seeds' pipeline); ``report.json`` records the values used."""

    focus_measure: Literal["tenengrad", "mlap", "sml", "glv", "tenv"] | None = Field(
        None, description="Per-pixel sharpness: Tenengrad (Sobel), modified Laplacian, sum-modified Laplacian, "
                          "gray-level variance, Tenengrad variance.")
    window_px: int | None = Field(None, ge=1, le=63, description="Side of the box aggregating the focus measure, "
                                                                 "px; odd.")
    interpolation: Literal["gaussian", "quadratic", "none"] | None = Field(
        None, description="Sub-step interpolation of the focus-curve peak.")
    refine: bool | None = Field(None, description="Guided-filter refinement and outlier removal (seeds 000/001).")
    min_confidence: float | None = Field(None, ge=0, lt=1, description="Points whose focus curve is flatter are "
                                                                       "invalid; 0..1 (0: off, the default).")
    max_uncertainty_um: float | None = Field(
        None, gt=0, description="Points (and edge points) whose 1-sigma height uncertainty is larger are invalid, µm; "
                                f"unset: {DEFAULT_MAX_UNCERTAINTY_STEPS:g} of the Z step. The uncertainty of every "
                                "point is in uncertainty.tiff (docs/processing.md).")
    eff_upper: float | None = Field(None, gt=0, lt=1, description="Edge from focus: upper hysteresis threshold, "
                                                                  f"a quantile of the gradient magnitude "
                                                                  f"({_EFF_DEFAULTS['upper'].default:g}).")
    eff_lower: float | None = Field(None, gt=0, lt=1, description="Edge from focus: lower hysteresis threshold, "
                                                                  f"a quantile of the gradient magnitude "
                                                                  f"({_EFF_DEFAULTS['lower'].default:g}).")
    aggregation: Literal["box", "afva"] | None = Field(
        None, description="How the focus volume is aggregated: `box` (the window above) or `afva`, seed 001's "
                          "adaptive aggregation, a small CNN trained once on simulated sweeps (seconds on a CPU; "
                          "with adaptation epochs the job's progress reports `eta_s`; docs/afva.md says when it "
                          "pays).")
    afva_epochs: int | None = Field(None, ge=0, le=1000, description=f"AFVA adaptation epochs on this stack "
                                                                      f"({SFF_DEFAULTS['afva_epochs']}); 0: the prior "
                                                                      "as trained; the time budget scales with it.")
    afva_seed: int | None = Field(None, ge=0, description=f"AFVA adaptation's crops and noise "
                                                          f"({SFF_DEFAULTS['afva_seed']}): the same seed and stack "
                                                          "give the same result on the same device.")
    step_height: StepHeight | None = Field(None, description="Also report a step height between two regions.")

    @field_validator("window_px")
    @classmethod
    def _odd(cls, value: int | None) -> int | None:
        if value is not None and value % 2 == 0:
            raise ValueError(f"must be odd, got {value}")
        return value

    @model_validator(mode="after")
    def _thresholds_ordered(self) -> "ProcessingOptions":
        if self.eff_lower is not None and self.eff_upper is not None and self.eff_lower >= self.eff_upper:
            raise ValueError(f"eff_lower ({self.eff_lower}) must be below eff_upper ({self.eff_upper})")
        return self


class _SpecBase(Model):
    outputs: list[Output] = Field(["sff"], min_length=1, description="`sff` dense depth, `eff` edge depth.")
    processing: ProcessingOptions = Field(default_factory=ProcessingOptions)

    @field_validator("outputs")
    @classmethod
    def _unique_outputs(cls, value: list[str]) -> list[str]:
        if len(set(value)) != len(value):
            raise ValueError("each output may be named once")
        return value


class CaptureSettings(Model):
    """Camera and light settings of a job that takes frames; unset ones take the configuration's."""

    exposure_us: float | None = Field(None, gt=0, description="Exposure time, µs; the configured one if unset.")
    gain_db: float | None = Field(None, ge=0, description="Analog gain, dB; the configured one if unset.")
    light: dict[str, Annotated[float, Field(ge=0, le=100)]] | None = Field(
        None, description="Intensity per LED channel, %, e.g. `{\"A\": 40}`; other channels off. "
                          "Unset: the configuration's light.default_intensity_pct (A at 50 % by default).")
    settle_s: float | None = Field(None, ge=0, le=10, description="Extra wait after on-target, s; configured if unset.")


class ZSweepSpec(_SpecBase, CaptureSettings):
    """Acquire a focus stack on the instrument and process it."""

    kind: Literal["zsweep"] = "zsweep"
    z_um: ZPositions

    model_config = {"json_schema_extra": {"examples": [
        {"kind": "zsweep", "z_um": {"start": 0, "stop": 200, "step": 6}, "exposure_us": 2000,
         "light": {"A": 40}, "outputs": ["sff", "eff"]},
        {"kind": "zsweep", "z_um": [0, 5, 10, 20, 40], "outputs": ["sff"]},
    ]}}


class ProcessSpec(_SpecBase):
    """Process an uploaded stack (multi-page TIFF or `.npy`, K x H x W) taken at the given heights."""

    kind: Literal["process"] = "process"
    upload: str = Field(description="Id of an upload (`POST /api/v1/uploads`).")
    z_um: ZPositions
    px_um: float | None = Field(None, gt=0, description="Lateral pixel size, µm; the instrument's if unset.")

    model_config = {"json_schema_extra": {"examples": [
        {"kind": "process", "upload": "u_3f2a9c1d0b7e", "z_um": [0, 6, 12, 18], "outputs": ["sff", "eff"]},
    ]}}


class ReprocessSpec(_SpecBase):
    """Run processing again on the stored raw data of a finished job, with new options."""

    kind: Literal["reprocess"] = "reprocess"
    job: str = Field(description="Id of the job whose raw data is processed.")

    model_config = {"json_schema_extra": {"examples": [
        {"kind": "reprocess", "job": "j_5d1c0a9e3b21", "outputs": ["eff"], "processing": {"window_px": 7}},
    ]}}


MAX_FRAMES = 64
"""Most frames one snapshot, burst or white image may average or fuse."""

FixedZ = Annotated[float | None, Field(None, description="Stage height to take the frames at, µm; unset: where the "
                                                         "stage is.")]


def _frames(default: int, low: int, what: str):
    return Field(default, ge=low, le=MAX_FRAMES, description=what)


class CalibrateMlaSpec(CaptureSettings):
    """Calibrate the micro-lens array: average a white (flat-field) image, find the lenslet grid, store it as the
    next calibration version (``GET /api/v1/calibrations/mla``). A white, featureless target must be under the lens
    (the simulated instrument places one for the duration of the job)."""

    kind: Literal["calibrate_mla"] = "calibrate_mla"
    frames: int = _frames(8, 1, "Frames averaged into the white image.")
    z_um: FixedZ
    packing: Literal["auto", "rectangular", "hexagonal"] = Field(
        "auto", description="Expected lenslet packing; `auto` takes what the image shows.")
    gap_um: float | None = Field(
        None, gt=0, description="MLA-to-sensor distance, µm, stored with the grid for disparity -> height; unset: "
                                "the configuration's design value, optics.mla gap_um (from its image_distance_um).")

    model_config = {"json_schema_extra": {"examples": [{"kind": "calibrate_mla", "frames": 8, "light": {"A": 60}}]}}


class _LightFieldSpec(CaptureSettings):
    z_um: FixedZ
    range_um: tuple[float, float] | None = Field(
        None, description="Heights to search, µm relative to the stage's focal plane, (low, high); unset: "
                          "disparities within +-20 % of the focal plane's.")
    n_planes: int = Field(64, ge=8, le=128, description="Refocused planes, evenly spaced in disparity.")
    processing: ProcessingOptions = Field(
        default_factory=ProcessingOptions, description="Shape-from-focus options for the refocused stack "
                                                       "(the `eff_*` options do not apply).")
    cost: Literal["focus", "variance"] = Field(
        "focus", description="What picks each point's plane: `focus`, the focus measure of the refocused images "
                             "(seeds 000/001); `variance`, the agreement of the views behind each point (more "
                             "accurate on the simulator, docs/lightfield.md; box aggregation, no focus measure; "
                             "about twice the refocusing time).")

    @field_validator("range_um")
    @classmethod
    def _range_ordered(cls, value: tuple[float, float] | None) -> tuple[float, float] | None:
        if value is not None and not (math.isfinite(value[0]) and math.isfinite(value[1]) and value[0] < value[1]):
            raise ValueError(f"must be two finite heights (low, high) with low < high, got {list(value)}")
        return value

    @field_validator("processing")
    @classmethod
    def _no_edges(cls, value: ProcessingOptions) -> ProcessingOptions:
        if value.eff_upper is not None or value.eff_lower is not None:
            raise ValueError("eff_upper/eff_lower apply to Z-sweeps (edge from focus), not to light-field depth")
        if value.max_uncertainty_um is not None:
            # The uncertainty model is calibrated on Z-sweep slices; light-field depth keeps its own validity.
            raise ValueError("max_uncertainty_um applies to Z-sweeps, not to light-field depth")
        return value

    @field_validator("cost")
    @classmethod
    def _variance_needs_box(cls, value: str, info: ValidationInfo) -> str:
        processing = info.data.get("processing")
        if value == "variance" and processing is not None:
            if processing.aggregation == "afva":
                raise ValueError("'variance' aggregates with the box window only, not processing.aggregation "
                                 "'afva'")
            if processing.focus_measure is not None:
                raise ValueError("'variance' has no focus measure; leave processing.focus_measure unset")
        return value


class SnapshotSpec(_LightFieldSpec):
    """One raw frame (or the average of a few) on the autostereoscopic head -> refocusing + depth with the current
    MLA calibration. Needs a ``calibrate_mla`` job first (409 otherwise)."""

    kind: Literal["snapshot"] = "snapshot"
    frames: int = _frames(1, 1, "Frames averaged into the light-field frame.")

    model_config = {"json_schema_extra": {"examples": [
        {"kind": "snapshot", "range_um": [-30, 90], "n_planes": 64},
        {"kind": "snapshot", "frames": 4, "light": {"A": 40}},
        {"kind": "snapshot", "range_um": [-30, 90], "cost": "variance"},
    ]}}


class BurstSpec(_LightFieldSpec):
    """A burst at a fixed height, registered (inter-frame offsets in ``report.json``) and super-resolved; on the
    autostereoscopic head the enhanced frame is refocused into depth (``range_um``, ``n_planes``, ``processing``
    apply only there)."""

    kind: Literal["burst"] = "burst"
    frames: int = _frames(4, 2, "Frames in the burst.")
    interval_s: float = Field(0.0, ge=0, le=1, description="Wait between frames, s (0: as fast as the camera).")
    scale: int = Field(2, ge=2, le=4, description="Output pixels per input pixel.")
    method: Literal["bicubic", "classical", "network"] = Field(
        "classical", description="`bicubic` frame 0 alone (reference), `classical` registration + MAP fusion, "
                                 "`network` the classical registration and fusion at x2 refined by a trained CNN "
                                 "(docs/superres.md).")
    max_shift_px: float | None = Field(None, gt=0, description="Largest inter-frame offset accepted, px; default a "
                                                               "quarter of the shorter side.")
    solve_scale: int | None = Field(
        None, ge=2, le=4, description="`classical` only: solve the fusion at this scale and resample bicubically to "
                                      "`scale` (2 at scale 4: 2.6x faster, -0.02 dB on aliasing optics, -0.6 dB "
                                      "on blurrier ones; docs/superres.md). Default `scale`.")

    @field_validator("solve_scale")
    @classmethod
    def _solve_scale_fits(cls, value: int | None, info: ValidationInfo) -> int | None:
        method, scale = info.data.get("method"), info.data.get("scale")
        if value is not None and method != "classical":
            raise ValueError(f"applies to method 'classical', not {method!r}")
        if value is not None and scale is not None and value > scale:
            raise ValueError(f"must not exceed scale ({scale}), got {value}")
        return value

    model_config = {"json_schema_extra": {"examples": [
        {"kind": "burst", "frames": 4, "scale": 2, "method": "classical"},
        {"kind": "burst", "frames": 4, "scale": 4, "method": "classical", "solve_scale": 2},
    ]}}


PROGRAM_NAME_PATTERN = r"^[a-z0-9][a-z0-9_.-]{0,63}$"
"""Program names: lower-case letters, digits, ``_ . -``; they are URL path segments and file names."""
ContextValue = Annotated[str, Field(max_length=200)] | int | float | bool


class ProgramRunFields(Model):
    """What a run of a measurement program adds to the program: the part, and where the data come from."""

    part_id: SafeText | None = Field(None, min_length=1, max_length=100,
                                     description="Part (article, drawing) number of the measured part.",
                                     examples=["bp-7702"])
    serial: SafeText = Field(min_length=1, max_length=100, description="Serial number of the measured part.",
                             examples=["4711"])
    context: dict[Annotated[str, Field(min_length=1, max_length=64)], ContextValue] = Field(
        default_factory=dict, max_length=32, description="Free-form facts kept with the result (order, operator, "
                                                         "machine...).", examples=[{"order": "A-1020",
                                                                                    "machine": "DMU-3"}])
    version: int | None = Field(None, ge=1, description="Program version to run; unset: the current one (the job "
                                                        "records the version it ran).")
    sha256: str | None = Field(None, pattern=r"^[0-9a-f]{64}$",
                               description="SHA-256 of the version's definition; filled in at submission. Given, it "
                                           "must match the version run (409 otherwise), so a caller can pin "
                                           "exactly what it validated.")
    upload: str | None = Field(None, description="Evaluate an upload (`POST /api/v1/uploads`) instead of "
                                                 "acquiring: a focus stack, processed with the program's "
                                                 "processing options, or an X3P height map, evaluated as it is.")
    z_um: ZPositions | None = Field(None, description="With a stack `upload`: the heights of its slices, µm.")
    px_um: float | None = Field(None, gt=0, description="With a stack `upload`: lateral pixel size, µm; the "
                                                        "instrument's if unset.")

    @model_validator(mode="after")
    def _upload_fields(self) -> "ProgramRunFields":
        if self.upload is None and (self.z_um is not None or self.px_um is not None):
            raise ValueError("z_um and px_um describe an uploaded stack; give upload too, or leave them out to "
                             "acquire with the program's settings")
        return self


class ProgramSpec(ProgramRunFields):
    """Run a measurement program (``POST /api/v1/programs/{name}/runs`` submits this): acquire (or take an upload),
    process, evaluate, judge against the tolerances. The job keeps the exact version and hash it ran."""

    kind: Literal["program"] = "program"
    program: str = Field(pattern=PROGRAM_NAME_PATTERN, description="Program name.", examples=["bond-pad-height"])

    model_config = {"json_schema_extra": {"examples": [
        {"kind": "program", "program": "bond-pad-height", "serial": "4711", "part_id": "bp-7702",
         "context": {"order": "A-1020"}},
    ]}}


_SPECS = (ZSweepSpec, ProcessSpec, ReprocessSpec, CalibrateMlaSpec, SnapshotSpec, BurstSpec, ProgramSpec)
JobSpec = Annotated[Union[_SPECS], Field(discriminator="kind")]
"""Everything ``POST /api/v1/jobs`` accepts."""

JOB_KINDS = tuple(spec.model_fields["kind"].default for spec in _SPECS)
"""The ``kind`` of every job spec, in the order of :data:`JobSpec`."""

class JobState(str, Enum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"
    interrupted = "interrupted"

    @property
    def finished(self) -> bool:
        return self not in (JobState.queued, JobState.running)


class Progress(Model):
    phase: Literal["queued", "acquiring", "processing", "waiting_for_gpu", "writing", "done"] = Field(
        "queued", description="What the job is doing now. `waiting_for_gpu`: its GPU step waits for a worker of "
                              "the Dask cluster with a GPU (`[processing] gpu = \"wait\"`); `processing` again "
                              "once one joins.")
    done: int = Field(0, ge=0, description="Slices acquired (or processed) so far.")
    total: int = Field(0, ge=0, description="Slices in the job.")
    fraction: float = Field(0.0, ge=0, le=1, description="Overall progress, 0..1.")
    eta_s: float | None = Field(None, ge=0, description="Estimated seconds until the current phase ends, when "
                                                        "the job can tell (AFVA training); null otherwise.")


class ProgramRef(Model):
    """The exact program version a job ran, and the part it measured."""

    name: str = Field(description="Program name.")
    version: int = Field(description="The version run.")
    sha256: str = Field(description="SHA-256 of that version's definition.")
    part_id: str | None = None
    serial: str
    context: dict[str, ContextValue] = Field(default_factory=dict)
    url: str = Field(description="The program version.")


class Job(Model):
    """A job as the API reports it."""

    id: str = Field(description="Job id, `j_` + 12 hex digits.", examples=["j_5d1c0a9e3b21"])
    kind: str = Field(description="The spec's kind: `zsweep`, `process`, `reprocess`, `calibrate_mla`, `snapshot`, "
                                  "`burst`, `program`.")
    state: JobState = Field(description="queued, running, succeeded, failed, cancelled, or interrupted (the "
                                        "service stopped while it ran).")
    spec: JobSpec = Field(description="The spec as accepted, defaults filled in.")
    created_at: datetime = Field(description="Submission time, UTC.")
    started_at: datetime | None = Field(None, description="When it started running, UTC.")
    finished_at: datetime | None = Field(None, description="When it reached a final state, UTC.")
    progress: Progress
    error: str | None = Field(None, description="Why the job failed, was cancelled or interrupted.")
    warnings: list[str] = Field(default_factory=list)
    submitted_by: str | None = Field(None, description="Who submitted it: the API key's id (`system` for the "
                                                       "service itself); null for jobs from before this was kept.")
    program: ProgramRef | None = Field(None, description="Kind `program`: the version run and the part.")
    verdict: Verdict | None = Field(None, description="Kind `program`, once evaluated: `nok` if any characteristic "
                                                      "is out of tolerance, else `not_evaluable` if any could not "
                                                      "be evaluated, else `ok`.")
    characteristics: list[Characteristic] = Field(
        default_factory=list, description="Kind `program`, once evaluated: each characteristic with its value, "
                                          "unit, uncertainty, tolerance and verdict (also in "
                                          "`characteristics.json`).")
    url: str = Field(description="This resource.")
    events_url: str = Field(description="Server-Sent Events of this job.")
    results_url: str = Field(description="Listing of the job's result files.")


class JobPage(Model):
    """One page of jobs, newest first."""

    items: list[Job]
    total: int = Field(description="Jobs matching the filter.")
    limit: int = Field(description="Page size asked for.")
    offset: int = Field(description="Jobs skipped before this page.")
    next: str | None = Field(None, description="URL of the next page, if any.")


class JobEvent(Model):
    """The data of one Server-Sent Event; the SSE `event:` field repeats `type`."""

    type: Literal["state", "progress", "warning"] = Field(description="What happened.")
    job: str = Field(description="Job id.")
    state: JobState = Field(description="The job's state after the event.")
    progress: Progress
    message: str | None = Field(None, description="The warning or error text, when there is one.")
