"""Measurement programs: what to acquire, how to process it, what to evaluate, and the tolerances.

A program is named, versioned (every change is a new immutable version) and identified by the SHA-256 of its
definition's canonical JSON. A run of it (``POST /api/v1/programs/{name}/runs``) is a job of kind ``program``.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Union

from pydantic import Field, field_validator

from api_schemas.common import Model
from api_schemas.evaluation import EvaluationPlan, Tolerance
from api_schemas.jobs import PROGRAM_NAME_PATTERN, BurstSpec, ProgramRunFields, SnapshotSpec, ZSweepSpec

Acquisition = Annotated[Union[ZSweepSpec, SnapshotSpec, BurstSpec], Field(discriminator="kind")]
"""What a program acquires, with its processing options: a job spec of one of these kinds."""


class ProgramDefinition(EvaluationPlan):
    """The content of one program version (what its hash covers)."""

    description: str = Field("", max_length=500, description="What the program measures, for people.")
    acquisition: Acquisition = Field(description="A `zsweep`, `snapshot` or `burst` job spec (its `processing` "
                                                 "options included); a run on an upload takes only its "
                                                 "`outputs` and `processing`.")
    tolerances: dict[str, Tolerance] = Field(
        min_length=1, description="Per characteristic name (`STEP_ID.NAME`, e.g. `pad.height`): nominal, limits, "
                                  "unit. At least one: a program without a tolerance could only ever say ok.")

    @field_validator("acquisition")
    @classmethod
    def _has_a_height_map(cls, value: ZSweepSpec | SnapshotSpec | BurstSpec) -> ZSweepSpec | SnapshotSpec | BurstSpec:
        if isinstance(value, ZSweepSpec) and "sff" not in value.outputs:
            raise ValueError(f"outputs {value.outputs} lack 'sff': a program evaluates the dense height map")
        return value


class ProgramCreate(ProgramDefinition):
    """``POST /api/v1/programs``: a new program's name and its first version."""

    name: str = Field(pattern=PROGRAM_NAME_PATTERN, description="Program name (lower case, digits, `_ . -`).",
                      examples=["bond-pad-height"])


class Program(Model):
    """One version of a program as the API reports it."""

    name: str = Field(description="Program name.")
    version: int = Field(description="Version, counting from 1; every change makes the next.")
    sha256: str = Field(description="SHA-256 of the definition's canonical JSON (sorted keys, no spaces, UTF-8, "
                                    "defaults filled in), as jobs record it.")
    created_at: datetime = Field(description="When this version was made, UTC.")
    source: str = Field(description="Where it came from: `api:KEY_ID` or `file:programs/NAME.toml`.")
    definition: ProgramDefinition
    url: str = Field(description="This version.")
    runs_url: str = Field(description="Where to POST a run.")


class ProgramList(Model):
    items: list[Program] = Field(description="The current version of every program, by name.")


class ProgramRun(ProgramRunFields):
    """``POST /api/v1/programs/{name}/runs``: the part measured and, optionally, the version and an upload."""

    model_config = {"json_schema_extra": {"examples": [
        {"serial": "4711", "part_id": "bp-7702", "context": {"order": "A-1020", "operator": "kim"}},
    ]}}
