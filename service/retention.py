"""Deleting jobs and uploads, by an admin (``DELETE /api/v1/jobs/{id}``, ``DELETE /api/v1/uploads/{id}``) or by
the retention policy of the instrument configuration (``[retention]``), and the start-up sweep that keeps records
and files consistent.

Order of a deletion: the record goes first, in one transaction with its audit line
(:meth:`service.store.Store.delete_job`), then the files. A crash in between leaves files that no record names,
never a record that names missing files; :func:`sweep_orphans` removes such files at the next start, before the
service accepts uploads, and only those unchanged for an hour (an upload writes its files before its record, so a
sweep could otherwise take one in progress, on storage shared with another instance).

What refers to what: a ``reprocess`` job reads another job's raw data, a ``process`` job or a program run on an
upload reads that upload. While such a job is queued or running, what it reads is not deleted (409 through the
API, skipped by retention). Once it has finished it holds its own results, so the job or upload it read may go;
its record keeps the id it read. A job's saved evaluations are rows of the job store and go in the transaction
of its record. The audit trail keeps a line for every deletion and every retention run.
"""

from __future__ import annotations

import logging
import os
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from drivers.config import RetentionConfig
from service import storage
from service.files import DataDir
from service.store import SYSTEM, StillActive, Store

log = logging.getLogger(__name__)
DAY_S = 86400.0
ORPHAN_GRACE_S = 3600.0
"""A directory without a record is swept only once it has not changed for this long: on storage that several
instances share, another instance's upload may be under way (its files come before its record)."""


def _size(path: Path) -> int:
    """Bytes of the files under ``path`` (0 if it does not exist)."""
    total = 0
    for root, _, files in os.walk(path):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_size
            except FileNotFoundError:  # removed meanwhile
                pass
    return total


def _remove(path: Path, data: DataDir, prefix: str, under: str = "", dry_run: bool = False) -> int:
    """Delete the tree at ``path`` and the objects of the set ``prefix`` (those under ``under``) in the store of
    record; returns the bytes the tree held."""
    freed = _size(path)
    if not dry_run:
        shutil.rmtree(path, ignore_errors=True)
        storage.delete_set(data, prefix, under)
    return freed


def delete_job(store: Store, data: DataDir, job_id: str, actor: str) -> int | None:
    """Delete a finished job: its record (audited as ``actor``), then its directory. Returns the bytes freed, or
    ``None`` if there is no such job; :class:`service.store.StillActive` if it is still needed."""
    if store.delete_job(job_id, actor) is None:
        return None
    return _remove(data.job(job_id), data, storage.job_prefix(job_id))


def delete_upload(store: Store, data: DataDir, upload_id: str, actor: str) -> int | None:
    """As :func:`delete_job` for an upload."""
    if store.delete_upload(upload_id, actor) is None:
        return None
    return _remove(data.upload(upload_id), data, storage.upload_prefix(upload_id))


@dataclass
class Report:
    """What :func:`apply` deleted (or would): the fields of :class:`api_schemas.audit.RetentionReport`."""

    dry_run: bool
    keep_days: float | None
    keep_raw_days: float | None
    jobs: list[str] = field(default_factory=list)
    uploads: list[str] = field(default_factory=list)
    raw: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    freed_bytes: int = 0


def apply(store: Store, data: DataDir, policy: RetentionConfig, *, now: float | None = None,
          dry_run: bool = False, actor: str = SYSTEM) -> Report:
    """Delete what ``policy`` keeps no longer, as of ``now`` (epoch seconds; default: the current time).

    Finished jobs of this instance that finished more than ``keep_days`` ago (record, results, raw data) and
    uploads made more than ``keep_days`` ago; the raw frames (``raw/``) of jobs that finished more than
    ``keep_raw_days`` ago. What a queued or running job reads is skipped. A run that deleted something writes
    one ``retention.run`` audit line (besides each deletion's own); ``dry_run`` deletes nothing.
    """
    now = time.time() if now is None else now
    report = Report(dry_run=dry_run, keep_days=policy.keep_days, keep_raw_days=policy.keep_raw_days)
    detail = f"retention: older than {policy.keep_days:g} days" if policy.keep_days else ""
    if policy.keep_days is not None:
        before = now - policy.keep_days * DAY_S
        for ids, delete, path, prefix, kept in (
                (store.finished_before(before), store.delete_job, data.job, storage.job_prefix, report.jobs),
                (store.uploaded_before(before), store.delete_upload, data.upload, storage.upload_prefix,
                 report.uploads)):
            for ident in ids:
                try:
                    delete(ident, actor, detail, dry_run=dry_run)
                except StillActive:
                    report.skipped.append(ident)
                    continue
                kept.append(ident)
                report.freed_bytes += _remove(path(ident), data, prefix(ident), dry_run=dry_run)
    if policy.keep_raw_days is not None:
        for job_id in store.finished_before(now - policy.keep_raw_days * DAY_S):
            raw = data.raw(job_id)
            if job_id in report.jobs or not raw.is_dir():
                continue
            try:
                store.check_unused(job_id, "job")
            except StillActive:
                report.skipped.append(job_id)
                continue
            report.raw.append(job_id)
            report.freed_bytes += _remove(raw, data, storage.job_prefix(job_id), "raw/", dry_run)
    if not dry_run and (report.jobs or report.uploads or report.raw):
        store.record(actor, "retention.run", None, f"{len(report.jobs)} jobs, {len(report.uploads)} uploads, "
                                                   f"raw data of {len(report.raw)} jobs; {report.freed_bytes} bytes")
    return report


def sweep_orphans(store: Store, data: DataDir, *, grace_s: float = ORPHAN_GRACE_S) -> list[str]:
    """At start, before serving: delete the job and upload directories that no record names (a deletion cut off
    between its commit and its files, or an upload cut off before its record) and that have not changed for
    ``grace_s``. Returns their paths."""
    swept, settled = [], time.time() - grace_s
    for parent, exists in ((data.root / "jobs", store.job), (data.root / "uploads", store.upload)):
        for path in sorted(parent.iterdir()):
            if path.is_dir() and path.stat().st_mtime < settled and exists(path.name) is None:
                shutil.rmtree(path, ignore_errors=True)
                swept.append(str(path))
    if swept:
        log.warning("removed %d directories without a record (a deletion or upload cut off): %s", len(swept),
                    ", ".join(swept))
    return swept


class RetentionTimer:
    """Applies the policy at start and then every ``interval_s`` (a day) in its own thread, until :meth:`stop`."""

    def __init__(self, store: Store, data: DataDir, policy: RetentionConfig, interval_s: float = DAY_S) -> None:
        self._store, self._data, self._policy, self._interval_s = store, data, policy, interval_s
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="retention", daemon=True)

    @property
    def enabled(self) -> bool:
        return self._policy.keep_days is not None or self._policy.keep_raw_days is not None

    def start(self) -> None:
        if self.enabled:
            self._thread.start()

    def stop(self) -> None:
        self._stopping.set()
        if self._thread.is_alive():
            self._thread.join(timeout=30)

    def _run(self) -> None:
        while not self._stopping.is_set():
            try:
                report = apply(self._store, self._data, self._policy)
                log.info("retention: deleted %d jobs, %d uploads, raw data of %d jobs (%d bytes)",
                         len(report.jobs), len(report.uploads), len(report.raw), report.freed_bytes)
            except Exception:  # a database hiccup must not end the daily runs
                log.exception("retention run failed; next try in %.0f s", self._interval_s)
            self._stopping.wait(self._interval_s)
