"""The data directory on disk, and atomic writes.

Layout::

    DATA_DIR/omm3d.sqlite           job records, results index, uploads, API keys
    DATA_DIR/jobs/ID/job.json       the job's full settings, the instrument configuration, software versions
    DATA_DIR/jobs/ID/raw/           frame_0000.tiff ... and acquisition.json (positions read back, timestamps)
    DATA_DIR/jobs/ID/results/       depth.tiff, points.ply, report.json ...
    DATA_DIR/uploads/ID/stack.EXT   uploaded stacks

Every data file is written to a temporary name in the same directory and renamed into place, so a crash never
leaves a half-written file under a final name.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
from pathlib import Path

from drivers.config import StorageConfig
from processing.export import atomic_path  # one atomic write for the service's files and the results

_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")


def safe_name(name: str, *, what: str = "name") -> str:
    """``name`` if it is a plain file name (no separators, no ``..``, no hidden files); ``ValueError`` otherwise."""
    if not _SAFE_NAME.match(name) or ".." in name:
        raise ValueError(f"{what}: {name!r} is not a plain file name")
    return name


def write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json(path: Path, value: object) -> None:
    write_bytes(path, json.dumps(value, indent=2, default=str).encode("utf-8"))


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


class DataDirInUse(ValueError):
    """Another ``omm3d serve`` runs on the same data directory (two would run each other's jobs)."""


def lock_data_dir(root: str | Path) -> int:
    """Take the data directory for this process (until it exits); returns the lock's file descriptor.

    Raises :class:`DataDirInUse` naming the other process when it is already taken.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    fd = os.open(root / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        other = os.read(fd, 32).decode("ascii", errors="replace").strip() or "unknown"
        os.close(fd)
        raise DataDirInUse(f"data_dir: {root} is in use by another omm3d serve (pid {other})") from None
    os.ftruncate(fd, 0)
    os.write(fd, str(os.getpid()).encode("ascii"))
    return fd


class DataDir:
    """Paths inside the data directory, and the ``[storage]`` object store of record beside it (whose
    configuration it carries for :mod:`service.storage`; by default none: the data directory is the only copy)."""

    def __init__(self, root: str | Path, storage: StorageConfig | None = None) -> None:
        self.root = Path(root)
        self.storage = storage or StorageConfig()
        (self.root / "jobs").mkdir(parents=True, exist_ok=True)
        (self.root / "uploads").mkdir(parents=True, exist_ok=True)

    def job(self, job_id: str) -> Path:
        return self.root / "jobs" / safe_name(job_id, what="job")

    def raw(self, job_id: str) -> Path:
        return self.job(job_id) / "raw"

    def results(self, job_id: str) -> Path:
        return self.job(job_id) / "results"

    def result(self, job_id: str, name: str) -> Path:
        return self.results(job_id) / safe_name(name, what="result")

    def upload(self, upload_id: str) -> Path:
        return self.root / "uploads" / safe_name(upload_id, what="upload")

    def upload_stack(self, upload_id: str, fmt: str) -> Path:
        return self.upload(upload_id) / f"stack.{fmt}"
