"""The audit trail (who changed what, when) and the retention report."""

from __future__ import annotations

from datetime import datetime

from pydantic import Field

from api_schemas.common import Model


class AuditEntry(Model):
    """One line of the audit trail; lines are appended by the service and never changed."""

    seq: int = Field(description="Order of writing; a later line has a larger number.")
    at: datetime = Field(description="When, UTC.")
    actor: str = Field(description="Who: an API key's id, or `system` (the service itself: its start-up key, "
                                   "retention), `cli` (`omm3d` commands on the data directory), `file` (program "
                                   "files loaded at start).")
    actor_label: str = Field(description="The key's label when the line was written; empty for the others.")
    action: str = Field(description="What: `job.submitted`, `job.cancelled`, `job.deleted`, `upload.deleted`, "
                                    "`instrument.stopped`, `instrument.reset`, `instrument.reconnected`, "
                                    "`key.created`, `key.revoked`, `program.created`, `program.changed`, "
                                    "`retention.run`.")
    target: str | None = Field(None, description="The id it acted on (job, upload, key, `program/version`).")
    detail: str = Field(description="A short description.")


class AuditPage(Model):
    """One page of the audit trail, newest first."""

    items: list[AuditEntry]
    total: int = Field(description="Lines matching the filter.")
    limit: int = Field(description="Page size asked for.")
    offset: int = Field(description="Lines skipped before this page.")
    next: str | None = Field(None, description="URL of the next page, if any.")


class RetentionReport(Model):
    """What a retention run deleted, or with `dry_run` would delete."""

    dry_run: bool
    keep_days: float | None = Field(description="Finished jobs and uploads older than this are deleted; null: kept.")
    keep_raw_days: float | None = Field(description="The raw frames of finished jobs older than this are deleted "
                                                    "(the record and results stay); null: kept.")
    jobs: list[str] = Field(description="Jobs deleted (record, results, raw data).")
    uploads: list[str] = Field(description="Uploads deleted.")
    raw: list[str] = Field(description="Jobs whose raw frames were deleted.")
    skipped: list[str] = Field(description="Old enough but kept: read by a queued or running job.")
    freed_bytes: int = Field(description="Bytes of files deleted (or that would be).")
