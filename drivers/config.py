"""Instrument configuration: one TOML file, validated by pydantic.

Every section has defaults that describe the built-in simulated instrument, so ``load_config(None)`` (and
``omm3d`` without ``--config``) runs a complete simulated head. A real head overrides the backends and ports::

    [camera]
    backend = "genicam"
    cti = "/opt/vendor/lib/producer.cti"
    device = "0"
    [stage]
    backend = "gcs"
    port = "/dev/ttyUSB0"
    baudrate = 115200
    [light]
    backend = "pe"
    port = "/dev/ttyUSB1"
    baudrate = 57600

Unknown keys are errors (a misspelt ``baudrate`` must not silently fall back to the default).
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CameraConfig(_Section):
    backend: Literal["genicam", "simulated"] = "simulated"
    cti: str | None = Field(None, description="Path of the vendor's GenTL producer (.cti); genicam backend only.")
    device: str = Field("0", description="Serial number, device id, or index in the producer's device list.")
    # None leaves the camera as it is: some cameras (and the viky test producer) have no ExposureTime or Gain.
    exposure_us: float | None = Field(None, gt=0, description="Applied at connection; None keeps the camera's.")
    gain_db: float | None = Field(None, ge=0, description="Applied at connection; None keeps the camera's.")
    pixel_format: Literal["Mono8", "Mono10", "Mono12", "Mono16"] = "Mono8"
    timeout_s: float = Field(5.0, gt=0, description="Longest wait for one frame.")

    @model_validator(mode="after")
    def _genicam_needs_cti(self) -> "CameraConfig":
        if self.backend == "genicam" and not self.cti:
            raise ValueError("camera.cti: the genicam backend needs the path of a GenTL producer (.cti)")
        return self


class StageConfig(_Section):
    backend: Literal["gcs", "simulated"] = "simulated"
    port: str | None = Field(None, description="pyserial URL: /dev/ttyUSB0, socket://host:50000, loop://, a pty.")
    baudrate: int = Field(115200, gt=0)
    timeout_s: float = Field(1.0, gt=0, description="Longest wait for one answer from the controller.")
    min_um: float | None = Field(None, description="Soft travel limit; defaults to the controller's TMN?.")
    max_um: float | None = Field(None, description="Soft travel limit; defaults to the controller's TMX?.")
    velocity_um_s: float | None = Field(None, gt=0, description="Set at connection; controller default if unset.")
    settle_s: float = Field(0.0, ge=0, description="Extra wait after on-target, for mechanics the servo misses.")
    home_timeout_s: float = Field(60.0, gt=0)

    @model_validator(mode="after")
    def _check(self) -> "StageConfig":
        if self.backend == "gcs" and not self.port:
            raise ValueError("stage.port: the gcs backend needs a serial port or pyserial URL")
        if self.min_um is not None and self.max_um is not None and self.min_um >= self.max_um:
            raise ValueError(f"stage.min_um ({self.min_um}) must be below stage.max_um ({self.max_um})")
        return self


class LightConfig(_Section):
    backend: Literal["pe", "simulated"] = "simulated"
    port: str | None = Field(None, description="pyserial URL of the LED controller.")
    baudrate: int = Field(57600, gt=0)
    timeout_s: float = Field(1.0, gt=0)
    default_intensity_pct: dict[str, float] = Field(
        {"A": 50.0}, description="Illumination of a measurement that does not name one (channel -> percent)."
    )

    @model_validator(mode="after")
    def _check(self) -> "LightConfig":
        if self.backend == "pe" and not self.port:
            raise ValueError("light.port: the pe backend needs a serial port or pyserial URL")
        for channel, pct in self.default_intensity_pct.items():
            if not 0.0 <= pct <= 100.0:
                raise ValueError(f"light.default_intensity_pct.{channel}: {pct} is outside 0..100 %")
        return self


class MlaConfig(_Section):
    """Micro-lens array in front of the sensor (autostereoscopic head). Defaults: seed 001, Table 1."""

    pitch_um: float = Field(150.0, gt=0)
    focal_length_um: float = Field(5600.0, gt=0)
    # 5 f: each object point is seen by about ten elemental images. At 3 f only about 2 x 2 see it and the
    # refocused planes differ by ghosting rather than by blur (docs/lightfield.md measures both).
    image_distance_um: float = Field(28000.0, gt=0, description="Main lens's intermediate image to the MLA.")
    packing: Literal["rectangular", "hexagonal"] = "rectangular"
    rotation_deg: float = 0.0

    @model_validator(mode="after")
    def _lenslets_focus(self) -> "MlaConfig":
        if self.image_distance_um <= self.focal_length_um:
            raise ValueError(f"optics.mla.image_distance_um ({self.image_distance_um}) must exceed "
                             f"optics.mla.focal_length_um ({self.focal_length_um}) for the lenslets to focus")
        return self

    @property
    def gap_um(self) -> float:
        """Lenslet-to-sensor distance that focuses the intermediate image (thin-lens equation)."""
        return 1.0 / (1.0 / self.focal_length_um - 1.0 / self.image_distance_um)


class OpticsConfig(_Section):
    """Imaging optics. ``px_um`` (object-side pixel size) follows from sensor pixel and magnification."""

    kind: Literal["microscope", "autostereoscopic"] = "microscope"
    sensor_pixel_um: float = Field(3.45, gt=0)
    magnification: float = Field(5.0, gt=0)
    na: float = Field(0.28, gt=0, lt=1)
    wavelength_um: float = Field(0.55, gt=0)
    mla: MlaConfig | None = None

    @property
    def px_um(self) -> float:
        return self.sensor_pixel_um / self.magnification


class JobStoreConfig(_Section):
    """Where the job queue and the records live, and which of its jobs this service instance runs."""

    url: str | None = Field(None, description="sqlite:///FILE or postgresql://USER@HOST/DB (shared by several "
                                              "instances); None: omm3d.sqlite in the data directory. No password "
                                              "here (GET /config shows it): libpq's ~/.pgpass or PGPASSWORD.")
    head: str = Field("default", min_length=1, description="The head this instance's hardware jobs are for.")
    hardware: bool = Field(True, description="This instance owns the head and runs its hardware jobs; false: a "
                                             "processing-only instance.")
    offline: bool = Field(True, description="This instance runs processing jobs (process, reprocess) of any head.")
    instance: str | None = Field(None, description="This instance's id, stable across restarts; None: host name "
                                                   "and data directory.")
    lease_s: float = Field(30.0, gt=0, description="A running job is marked interrupted when its instance has not "
                                                   "renewed its lease for this long (crashed, or cut off).")

    @model_validator(mode="after")
    def _check(self) -> "JobStoreConfig":
        if self.url is not None:
            scheme, _, rest = self.url.partition("://")
            if scheme.split("+")[0] not in ("sqlite", "postgresql"):
                raise ValueError(f"jobstore.url: {self.url!r} is neither sqlite:///FILE nor postgresql://...")
            if ":" in rest.split("@")[0] and "@" in rest:
                raise ValueError("jobstore.url: no password in the URL (the configuration is readable over the "
                                 "API); put it in ~/.pgpass or PGPASSWORD")
        return self


class RetentionConfig(_Section):
    """How long the service keeps finished jobs and uploads (off by default); applied at start and daily
    (:mod:`service.retention`)."""

    keep_days: float | None = Field(None, gt=0, description="Finished jobs (record, results, raw data) and uploads "
                                                           "older than this are deleted; None keeps them.")
    keep_raw_days: float | None = Field(None, gt=0, description="The raw frames of finished jobs older than this "
                                                               "are deleted, their record and results kept; None "
                                                               "keeps them.")


class StorageConfig(_Section):
    """Where raw data, uploads and results are kept for other machines (:mod:`service.storage`): the data
    directory only (the default), or also an object store of record that other instances and workers read."""

    url: str | None = Field(None, description="s3://BUCKET/PREFIX (S3 or an S3-compatible store) or file:///DIR "
                                              "(a directory, e.g. a mount); None: the data directory alone. No "
                                              "credentials here (GET /config shows it): AWS_ACCESS_KEY_ID and "
                                              "AWS_SECRET_ACCESS_KEY, or a credentials file "
                                              "(AWS_SHARED_CREDENTIALS_FILE).")
    endpoint_url: str | None = Field(None, description="http(s)://HOST[:PORT] of an S3-compatible store (MinIO, "
                                                       "SeaweedFS, Ceph); None: AWS S3.")
    region: str | None = Field(None, description="The bucket's region; None: the environment's (AWS_REGION).")
    profile: str | None = Field(None, description="The profile of the credentials file to use; None: default.")

    @model_validator(mode="after")
    def _check(self) -> "StorageConfig":
        if self.url is None:
            if self.endpoint_url or self.region or self.profile:
                raise ValueError("storage.url: endpoint_url, region and profile need an s3:// url")
            return self
        scheme, sep, rest = self.url.partition("://")
        if scheme == "file" and sep:
            if not rest.startswith("/") or "/../" in f"{rest}/":
                raise ValueError(f"storage.url: {self.url!r} is not file:///ABSOLUTE/DIRECTORY")
            if self.endpoint_url or self.region or self.profile:
                raise ValueError("storage.url: endpoint_url, region and profile are for an s3:// url only")
            return self
        if scheme != "s3" or not sep:
            raise ValueError(f"storage.url: {self.url!r} is neither s3://BUCKET/PREFIX nor file:///DIRECTORY")
        bucket, _, prefix = rest.partition("/")
        if "@" in bucket or ":" in bucket:
            raise ValueError("storage.url: no credentials in the URL (the configuration is readable over the "
                             "API); use AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY or a credentials file")
        if not re.fullmatch(r"[a-z0-9][a-z0-9.-]{1,61}[a-z0-9]", bucket):
            raise ValueError(f"storage.url: {bucket!r} is not a bucket name (3-63 lower-case letters, digits, dots, "
                             "hyphens)")
        if prefix.strip("/") and any(part in ("", ".", "..") for part in prefix.strip("/").split("/")):
            raise ValueError(f"storage.url: the prefix {prefix!r} has an empty, '.' or '..' part")
        if self.endpoint_url is not None and not re.fullmatch(r"https?://[^/@\s]+/?", self.endpoint_url):
            raise ValueError(f"storage.endpoint_url: {self.endpoint_url!r} is not http(s)://HOST[:PORT] (no path, "
                             "no credentials)")
        return self


class SimulatorConfig(_Section):
    """The simulated instrument: what is under the lens and how the machine shakes. Used by simulated backends."""

    surface: Literal["step", "spherical_cap", "pyramids", "v_grooves", "ball_and_wire", "tilted_plane", "file"] = (
        "pyramids"
    )
    surface_file: str | None = Field(None, description="Height map (.npy or .tiff, µm) when surface = 'file'.")
    height_um: float = Field(100.0, gt=0, description="Characteristic height of the built-in surfaces.")
    sensor_width: int = Field(768, gt=0)
    sensor_height: int = Field(576, gt=0)
    vibration_rms_px: float = Field(0.0, ge=0, description="Machine vibration as frame jitter, RMS in pixels.")
    read_noise_e: float = Field(3.0, ge=0)
    full_well_e: float = Field(10000.0, gt=0)
    seed: int = 0


class CalibrationConfig(_Section):
    version: str = Field("uncalibrated", description="Recorded with every measurement that uses this calibration.")
    z_scale: float = Field(1.0, gt=0, description="Multiplies measured heights (from a step-height standard).")
    z_offset_um: float = 0.0


class ProcessingConfig(_Section):
    """Where the processing step of the offline and frame jobs runs (:mod:`service.executor`)."""

    address: str | None = Field(None, description="Dask scheduler, e.g. 'tls://scheduler:8786'; None processes "
                                                  "in the service's own process.")
    gpu: Literal["wait", "cpu"] = Field("wait", description="A GPU step when the cluster has no worker with "
                                                            "resources GPU=1: wait for one, or run it on a CPU worker.")
    concurrency: int = Field(1, ge=1, le=64, description="Offline jobs (process, reprocess, programs on uploads) "
                                                         "this instance runs at once, each claimed on its own; "
                                                         "with an address, about the cluster's worker count.")

    @model_validator(mode="after")
    def _check(self) -> "ProcessingConfig":
        if self.address is not None and not self.address.startswith(("tcp://", "tls://", "inproc://")):
            raise ValueError(f"processing.address: {self.address!r} is not a Dask scheduler address "
                             "(tcp://host:8786 or tls://host:8786)")
        return self


class OpcUaConfig(_Section):
    """The OPC UA server (OPC 40100-1 Machine Vision) beside the HTTP API (:mod:`service.opcua`, docs/opcua.md)."""

    enabled: bool = Field(False, description="Serve OPC UA too; off: one process, one port (HTTP).")
    host: str = Field("127.0.0.1", description="Address to listen on; 0.0.0.0 for every interface.")
    port: int = Field(4840, ge=1, le=65535, description="TCP port (4840 is the IANA port of OPC UA).")
    security_policies: list[Literal["Basic256Sha256_SignAndEncrypt", "Basic256Sha256_Sign", "None"]] = Field(
        ["Basic256Sha256_SignAndEncrypt"], min_length=1,
        description="Endpoints offered; 'None' (no signing, no encryption) only on a loopback host.")
    allow_anonymous: bool = Field(False, description="Sessions without a user get the viewer role.")
    client_certificates: Literal["any", "trusted"] = Field(
        "any", description="'trusted': only client application certificates in DATA_DIR/opcua/trusted/ (or issued "
                           "by a CA there), not revoked by a CRL in DATA_DIR/opcua/revoked/; a refused one is kept in "
                           "DATA_DIR/opcua/rejected/. 'any': every client certificate (the user is authenticated by "
                           "the API key either way).")
    http_url: str | None = Field(None, description="Base URL of the HTTP API in result file URLs; unset: the "
                                                   "address `omm3d serve` listens on.")

    @model_validator(mode="after")
    def _check(self) -> "OpcUaConfig":
        if "None" in self.security_policies and self.host not in ("127.0.0.1", "::1", "localhost"):
            raise ValueError(f"opcua.security_policies: 'None' sends everything in clear text; it is allowed only "
                             f"on a loopback host, not on {self.host!r}")
        return self


class InstrumentConfig(_Section):
    name: str = "omm3d simulated head"
    camera: CameraConfig = CameraConfig()
    stage: StageConfig = StageConfig()
    light: LightConfig = LightConfig()
    opcua: OpcUaConfig = OpcUaConfig()
    optics: OpticsConfig = OpticsConfig()
    simulator: SimulatorConfig = SimulatorConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    jobstore: JobStoreConfig = JobStoreConfig()
    processing: ProcessingConfig = ProcessingConfig()
    retention: RetentionConfig = RetentionConfig()
    storage: StorageConfig = StorageConfig()


class ConfigError(ValueError):
    """The configuration file is missing, not TOML, or not valid; the message names file and field."""


def load_config(path: str | Path | None) -> InstrumentConfig:
    """Read and validate an instrument configuration; ``None`` gives the built-in simulated instrument."""
    if path is None:
        return InstrumentConfig()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    try:
        return InstrumentConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{path}: {validation_summary(exc)}") from None


def validation_summary(exc: ValidationError) -> str:
    """A pydantic error as one line, each problem as ``dotted.field: message``."""
    return "; ".join(f"{'.'.join(str(p) for p in err['loc']) or 'value'}: {err['msg']}" for err in exc.errors())
