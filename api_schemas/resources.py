"""Uploads, results, instrument control, API keys and health."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import Field

from api_schemas.common import Model

Role = Literal["viewer", "operator", "admin"]


class Upload(Model):
    """A stored stack that `process` jobs name."""

    id: str
    filename: str = Field(description="The name the client sent (informative only).")
    format: Literal["tiff", "npy"]
    size_bytes: int
    sha256: str
    shape: list[int] = Field(description="K, H, W: slices, rows, columns.")
    dtype: str = Field(description="numpy dtype of the pixels, e.g. `uint8`.")
    created_at: datetime


class ResultFile(Model):
    name: str = Field(description="File name; download at `url`.", examples=["depth.tiff"])
    media_type: str = Field(examples=["image/tiff"])
    size_bytes: int
    sha256: str = Field(description="Hex SHA-256 of the file, to check a download.")
    description: str = Field("", description="What the file holds and in which units.")
    url: str


class ResultList(Model):
    job: str
    items: list[ResultFile]


class StageMove(Model):
    z_um: float = Field(description="Absolute target, µm, within the stage's travel.", examples=[100.0])
    timeout_s: float | None = Field(None, gt=0, le=600, description="Longest wait for on-target, s.")


class LightSet(Model):
    channels: dict[str, Annotated[float, Field(ge=0, le=100)]] = Field(
        description="Intensity per channel, % (0 switches it off); channels not named are switched off.",
        examples=[{"A": 40}])


class EmergencyStop(Model):
    reason: str = Field("emergency stop from the API", max_length=200, description="Recorded in the failed job.")


class DeviceHealth(Model):
    ok: bool
    message: str = ""


class InstrumentStatus(Model):
    """A snapshot of the head. Device sections are `null` when that device does not answer (see `health`)."""

    name: str
    owner: str | None = Field(description="Job id (or `api`) that holds the hardware now.")
    emergency_stopped: bool
    emergency_reason: str
    stage: dict | None = Field(description="position_um, target_um, on_target, moving, referenced, servo_on, "
                                           "velocity_um_s, travel_um.")
    light: dict | None = Field(description="Per channel: on, intensity_pct.")
    camera: dict | None = Field(description="info, settings (exposure_us, gain_db, pixel_format, roi), acquiring.")
    health: dict[str, DeviceHealth]
    px_um: float = Field(description="Lateral (object-side) pixel size, µm.")
    simulated: bool = Field(description="True when the simulated instrument runs.")


class KeyCreate(Model):
    role: Role
    label: str = Field("", max_length=100, description="Who or what uses the key.")


class ApiKey(Model):
    id: str
    role: Role
    label: str
    created_at: datetime
    revoked_at: datetime | None = None


class NewApiKey(ApiKey):
    key: str = Field(description="The secret. Shown once; only its hash is stored.")


class Health(Model):
    status: Literal["ok"] = "ok"
    version: str
    instrument: str
    emergency_stopped: bool
