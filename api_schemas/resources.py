"""Uploads, results, instrument control, API keys and health."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import Field

from api_schemas.common import Model, SafeText

Role = Literal["viewer", "operator", "admin"]


class Upload(Model):
    """A stored focus stack that `process` jobs name, or a height map (X3P) to evaluate."""

    id: str = Field(description="Upload id, `u_` + 12 hex digits; name it in a `process` job.")
    filename: str = Field(description="The name the client sent (informative only).")
    format: Literal["tiff", "npy", "x3p"] = Field(
        description="Recognised from the file's content, not its name: `tiff` and `npy` are focus stacks, `x3p` "
                    "a height map (ISO 25178-72), which a `process` job refuses.")
    size_bytes: int = Field(description="Size of the stored file, bytes.")
    sha256: str = Field(description="Hex SHA-256 of the stored file.")
    shape: list[int] = Field(description="K, H, W (slices, rows, columns) of a stack; H, W of a height map.")
    dtype: str = Field(description="numpy dtype of the pixels, e.g. `uint8` (`float64` µm for a height map).")
    px_um: float | None = Field(None, description="Height map: spacing along x (columns), µm; null for a stack.")
    py_um: float | None = Field(None, description="Height map: spacing along y (rows), µm; null for a stack.")
    created_at: datetime


class ResultFile(Model):
    name: str = Field(description="File name; download at `url`.", examples=["depth.tiff"])
    media_type: str = Field(examples=["image/tiff"])
    size_bytes: int = Field(description="File size, bytes.")
    sha256: str = Field(description="Hex SHA-256 of the file, to check a download.")
    description: str = Field("", description="What the file holds and in which units.")
    url: str = Field(description="Where to download it.")


class ResultList(Model):
    job: str = Field(description="Job id.")
    items: list[ResultFile]


class StageMove(Model):
    z_um: float = Field(description="Absolute target, µm, within the stage's travel.", examples=[100.0])
    timeout_s: float | None = Field(None, gt=0, le=600, description="Longest wait for on-target, s.")


class LightSet(Model):
    channels: dict[str, Annotated[float, Field(ge=0, le=100)]] = Field(
        description="Intensity per channel, % (0 switches it off); channels not named are switched off.",
        examples=[{"A": 40}])


class EmergencyStop(Model):
    reason: SafeText = Field("emergency stop from the API", max_length=200,
                             description="Recorded in the failed job.")


class DeviceHealth(Model):
    ok: bool = Field(description="The device answered the status read.")
    message: str = Field("", description="Its error when it did not.")
    connected: bool = Field(True, description="False while the link to the device (controller, camera) is lost.")
    lost_since: float | None = Field(None, description="When the link was lost (Unix time, s); null while connected.")
    reconnect_attempts: int = Field(0, description="Failed reconnection attempts since the link was lost.")
    retry_in_s: float = Field(0.0, description="When a status read tries to reconnect again, s (a job, a command "
                                               "and `POST /instrument/reconnect` try at once).")


class InstrumentStatus(Model):
    """A snapshot of the head. Device sections are `null` when that device does not answer (see `health`)."""

    name: str = Field(description="Name of the configured instrument.")
    owner: str | None = Field(description="Job id (or `api`) that holds the hardware now.")
    emergency_stopped: bool = Field(description="True while the emergency stop is latched (reset to release).")
    emergency_reason: str = Field(description="Why it was pressed; empty when not latched.")
    stage: dict | None = Field(description="position_um, target_um, on_target, moving, referenced, servo_on, "
                                           "velocity_um_s, travel_um.")
    light: dict | None = Field(description="Per channel: on, intensity_pct.")
    camera: dict | None = Field(description="info, settings (exposure_us, gain_db, pixel_format, roi), acquiring.")
    health: dict[str, DeviceHealth] = Field(description="Per device: ok, or the error it gave.")
    px_um: float = Field(description="Lateral (object-side) pixel size, µm.")
    simulated: bool = Field(description="True when the simulated instrument runs.")
    optics_kind: Literal["microscope", "autostereoscopic"] = Field(
        description="The head's optics: which job kinds apply (snapshot and calibrate_mla need autostereoscopic).")


class KeyCreate(Model):
    role: Role
    label: SafeText = Field("", max_length=100, description="Who or what uses the key.")
    expires_in_days: float | None = Field(None, gt=0, le=3650, description="The key is refused (401) this many "
                                                                           "days after it was made; null: never.")


class ApiKey(Model):
    id: str = Field(description="Key id (the second part of the key; not secret).")
    role: Role = Field(description="viewer reads; operator also submits, cancels, drives the hardware; admin also "
                                   "manages keys and reads the configuration.")
    label: str = Field(description="Who or what uses the key.")
    created_at: datetime = Field(description="UTC.")
    revoked_at: datetime | None = Field(None, description="UTC; a revoked key is refused (401).")
    expires_at: datetime | None = Field(None, description="UTC; from then on the key is refused (401). Null: never.")


class NewApiKey(ApiKey):
    key: str = Field(description="The secret. Shown once; only its hash is stored.")


class Health(Model):
    status: Literal["ok"] = "ok"
    version: str = Field(description="omm3d software version.")
    instrument: str = Field(description="Name of the configured instrument.")
    emergency_stopped: bool = Field(description="True while the emergency stop is latched.")
