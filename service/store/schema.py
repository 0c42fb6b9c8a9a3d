"""The job store's tables, for SQLite and PostgreSQL alike, and the one migration path that brings any earlier
database up to them.

The tables are SQLAlchemy Core metadata; :func:`migrate` creates what is missing (tables, then columns, then
indexes, all from this metadata), runs the data steps of the versions the database has not seen yet, and records
:data:`SCHEMA_VERSION` in ``schema_version``. A database of the releases before this table existed (the SQLite
file of every data directory so far) counts as version 1. Our own rather than Alembic: every change so far adds
nullable or defaulted columns, which the metadata alone describes, so a migration is its data step only (a few
lines here) instead of a script tree, an ``env.py`` and SQLite's batch mode; and the legacy databases carry no
Alembic stamp, so their version would have to be sniffed from their columns either way.
"""

from __future__ import annotations

import json
import time
from datetime import datetime
from pathlib import Path
from typing import Callable

import sqlalchemy as sa

SCHEMA_VERSION = 6
"""1: the first releases (no ``schema_version``); 2: jobs got lanes, ETA, program and evaluation columns;
3: jobs record their head, the instance running them and its lease, and a cancel request; heads are owned;
4: jobs are indexed by when they finished (what other instances relay to their event streams);
5: the audit trail; jobs record who submitted them, keys when they expire;
6: a job's saved evaluations, until then files of the data directory (:func:`evaluations_from_files`)."""

DEFAULT_HEAD = "default"
"""The head id of a configuration that names none (``[jobstore] head``); legacy hardware jobs get it."""

metadata = sa.MetaData()

# Epoch seconds (float) as every release before stored them; JSON documents as TEXT, which both backends index
# and compare the same way (nothing queries inside them).
jobs = sa.Table(
    "jobs", metadata,
    sa.Column("seq", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("id", sa.Text, unique=True, nullable=False),
    sa.Column("kind", sa.Text, nullable=False),
    sa.Column("state", sa.Text, nullable=False),
    sa.Column("spec", sa.Text, nullable=False),
    sa.Column("created_at", sa.Float, nullable=False),
    sa.Column("started_at", sa.Float),
    sa.Column("finished_at", sa.Float),
    sa.Column("phase", sa.Text, nullable=False, server_default=sa.text("'queued'")),
    sa.Column("done", sa.Integer, nullable=False, server_default=sa.text("0")),
    sa.Column("total", sa.Integer, nullable=False, server_default=sa.text("0")),
    sa.Column("fraction", sa.Float, nullable=False, server_default=sa.text("0")),
    sa.Column("eta_s", sa.Float),
    sa.Column("error", sa.Text),
    sa.Column("warnings", sa.Text, nullable=False, server_default=sa.text("'[]'")),
    sa.Column("lane", sa.Text),
    sa.Column("program", sa.Text),
    sa.Column("program_version", sa.Integer),
    sa.Column("program_sha256", sa.Text),
    sa.Column("evaluation", sa.Text),
    sa.Column("head", sa.Text),
    sa.Column("owner", sa.Text),
    sa.Column("lease_until", sa.Float),
    sa.Column("cancel_requested", sa.Integer, nullable=False, server_default=sa.text("0")),
    sa.Column("submitted_by", sa.Text),
    sa.Index("jobs_state", "state", "seq"),
    sa.Index("jobs_lane", "state", "lane", "seq"),
    sa.Index("jobs_finished", "finished_at"),
    sqlite_autoincrement=True,
)

idempotency = sa.Table(
    "idempotency", metadata,
    sa.Column("scope", sa.Text, primary_key=True),
    sa.Column("key", sa.Text, primary_key=True),
    sa.Column("request_hash", sa.Text, nullable=False),
    sa.Column("job_id", sa.Text, nullable=False),
    sa.Column("created_at", sa.Float, nullable=False),
)

results = sa.Table(
    "results", metadata,
    sa.Column("job_id", sa.Text, primary_key=True),
    sa.Column("name", sa.Text, primary_key=True),
    sa.Column("media_type", sa.Text, nullable=False),
    sa.Column("size_bytes", sa.BigInteger, nullable=False),
    sa.Column("sha256", sa.Text, nullable=False),
    sa.Column("description", sa.Text, nullable=False, server_default=sa.text("''")),
)

uploads = sa.Table(
    "uploads", metadata,
    sa.Column("id", sa.Text, primary_key=True),
    sa.Column("filename", sa.Text, nullable=False),
    sa.Column("format", sa.Text, nullable=False),
    sa.Column("size_bytes", sa.BigInteger, nullable=False),
    sa.Column("sha256", sa.Text, nullable=False),
    sa.Column("shape", sa.Text, nullable=False),
    sa.Column("dtype", sa.Text, nullable=False),
    sa.Column("created_at", sa.Float, nullable=False),
)

programs = sa.Table(
    "programs", metadata,
    sa.Column("name", sa.Text, primary_key=True),
    sa.Column("version", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("sha256", sa.Text, nullable=False),
    sa.Column("definition", sa.Text, nullable=False),
    sa.Column("created_at", sa.Float, nullable=False),
    sa.Column("source", sa.Text, nullable=False),
)

api_keys = sa.Table(
    "api_keys", metadata,
    sa.Column("id", sa.Text, primary_key=True),
    sa.Column("hash", sa.Text, nullable=False),
    sa.Column("role", sa.Text, nullable=False),
    sa.Column("label", sa.Text, nullable=False, server_default=sa.text("''")),
    sa.Column("created_at", sa.Float, nullable=False),
    sa.Column("revoked_at", sa.Float),
    sa.Column("expires_at", sa.Float),
)

audit = sa.Table(
    "audit", metadata,
    sa.Column("seq", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("at", sa.Float, nullable=False),
    sa.Column("actor", sa.Text, nullable=False),
    sa.Column("actor_label", sa.Text, nullable=False, server_default=sa.text("''")),
    sa.Column("action", sa.Text, nullable=False),
    sa.Column("target", sa.Text),
    sa.Column("detail", sa.Text, nullable=False, server_default=sa.text("''")),
    sa.Index("audit_at", "at"),
    sqlite_autoincrement=True,
)
"""Who changed what, when: appended by the store in the transaction of the change, never updated or deleted."""

evaluations = sa.Table(
    "evaluations", metadata,
    sa.Column("job_id", sa.Text, primary_key=True),
    sa.Column("number", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("record", sa.Text, nullable=False),
    sa.Column("created_at", sa.Float, nullable=False),
    sa.Column("created_by", sa.Text, nullable=False),
)
"""A finished job's height map evaluated again (``POST /jobs/{id}/evaluations``): numbered 1, 2 ... per job in
the order they were made, never changed; ``record`` the rest of the API's record (note, steps, tolerances,
characteristics, verdict, height map) as JSON."""

heads = sa.Table(
    "heads", metadata,
    sa.Column("head", sa.Text, primary_key=True),
    sa.Column("instance", sa.Text, nullable=False),
    sa.Column("lease_until", sa.Float, nullable=False),
)
"""Which service instance runs a head's hardware jobs, for as long as it renews its lease."""

schema_version = sa.Table(
    "schema_version", metadata,
    sa.Column("version", sa.Integer, nullable=False),
    sa.Column("migrated_at", sa.Float, nullable=False),
)


def _lanes_from_kinds(conn: sa.Connection) -> None:
    # Before lanes, the kind decided: the two processing kinds ran offline, every other kind on the hardware.
    conn.execute(jobs.update().where(jobs.c.lane.is_(None)).values(lane=sa.case(
        (jobs.c.kind.in_(("process", "reprocess")), "offline"), else_="hardware")))


def _heads_of_legacy_jobs(conn: sa.Connection) -> None:
    # A database from before heads served one head: its hardware jobs were submitted for the default one.
    conn.execute(jobs.update().where(jobs.c.head.is_(None)).values(head=DEFAULT_HEAD))


DATA_STEPS: dict[int, Callable[[sa.Connection], None]] = {2: _lanes_from_kinds, 3: _heads_of_legacy_jobs}
"""What a version changes in the data once its columns exist, by the version that introduced it."""


class SchemaTooNew(RuntimeError):
    """The database was migrated by a newer omm3d: this one would not know its columns' meaning."""


def db_now(dialect: sa.Dialect) -> sa.ColumnElement[float]:
    """The database server's clock in epoch seconds: leases are compared on one clock whatever host renews them."""
    # Typed float: SQLAlchemy would type EXTRACT as an integer and cast a lease added to it to one.
    if dialect.name == "postgresql":
        return sa.type_coerce(sa.func.extract("epoch", sa.func.clock_timestamp()), sa.Float)
    return sa.type_coerce((sa.func.julianday("now") - 2440587.5) * 86400.0, sa.Float)


def current_version(conn: sa.Connection) -> int:
    """The database's schema version: 0 if it is empty, 1 if it predates ``schema_version``."""
    inspector = sa.inspect(conn)
    if inspector.has_table("schema_version"):
        return conn.execute(sa.select(sa.func.max(schema_version.c.version))).scalar_one() or 0
    return 1 if inspector.has_table("jobs") else 0


def migrate(conn: sa.Connection) -> int:
    """Bring the database up to :data:`SCHEMA_VERSION` inside the caller's transaction; returns the version found.

    The caller holds the database's write lock (SQLite's ``BEGIN IMMEDIATE``, a PostgreSQL advisory lock), so two
    instances starting together migrate one after the other. Raises :class:`SchemaTooNew` for a newer database.
    """
    found = current_version(conn)
    if found > SCHEMA_VERSION:
        raise SchemaTooNew(f"jobstore.url: the database has schema version {found}, newer than this omm3d's "
                           f"{SCHEMA_VERSION}; upgrade omm3d")
    if found == SCHEMA_VERSION:
        return found
    metadata.create_all(conn)
    inspector = sa.inspect(conn)
    for table in metadata.sorted_tables:
        present = {column["name"] for column in inspector.get_columns(table.name)}
        for column in table.columns:
            if column.name not in present:
                _add_column(conn, table, column)
        for index in table.indexes:
            index.create(conn, checkfirst=True)
    if found:  # a new database has no rows to bring up
        for version in range(found + 1, SCHEMA_VERSION + 1):
            if version in DATA_STEPS:
                DATA_STEPS[version](conn)
    conn.execute(schema_version.delete())
    conn.execute(schema_version.insert().values(version=SCHEMA_VERSION, migrated_at=time.time()))
    return found


EVALUATION_FILES = "jobs/*/evaluations/[0-9][0-9][0-9][0-9].json"
"""Where the releases before version 6 kept a job's saved evaluations, under the data directory."""


def evaluations_from_files(conn: sa.Connection, data_dir: Path) -> list[Path]:
    """Move the evaluations that a release before version 6 kept as files of ``data_dir`` into ``evaluations``,
    inside the caller's transaction; returns the files whose evaluations the table now holds, for the caller to
    delete once it has committed.

    Run at every start, not as a version's data step: with PostgreSQL each instance has its own data directory,
    so each moves its own files at its first start after the upgrade, whichever instance migrated the database.
    A file's number is kept unless another instance's file took it first (then the job's next one); a file whose
    evaluation is already there (a start cut off between its commit and the deletion) is not moved twice; the
    files of a job without a record (deleted, its directory not yet swept) stay for the sweep.
    """
    moved = []
    for path in sorted(data_dir.glob(EVALUATION_FILES)):
        job_id = path.parent.parent.name
        # The job's row locked as a save locks it (Store.add_evaluation): an upgraded instance may be saving.
        if conn.execute(sa.select(jobs.c.id).where(jobs.c.id == job_id).with_for_update()).first() is None:
            continue
        saved = json.loads(path.read_text(encoding="utf-8"))
        row = {"job_id": job_id, "created_at": datetime.fromisoformat(saved["created_at"]).timestamp(),
               "created_by": saved["created_by"], "record": json.dumps(
                   {k: v for k, v in saved.items() if k not in ("id", "job", "created_at", "created_by")})}
        of_job = evaluations.c.job_id == job_id
        if conn.execute(sa.select(evaluations.c.number).where(
                of_job, *(evaluations.c[name] == value for name, value in row.items() if name != "job_id"))
                ).first() is None:
            taken = set(conn.execute(sa.select(evaluations.c.number).where(of_job)).scalars())
            conn.execute(evaluations.insert().values(
                number=saved["id"] if saved["id"] not in taken else max(taken) + 1, **row))
        moved.append(path)
    return moved


def _add_column(conn: sa.Connection, table: sa.Table, column: sa.Column) -> None:
    """``ALTER TABLE ... ADD COLUMN`` as the metadata declares it; existing rows get the server default."""
    if not column.nullable and column.server_default is None:
        raise RuntimeError(f"{table.name}.{column.name}: a column added to existing rows needs a server default")
    preparer = conn.dialect.identifier_preparer
    default = f" DEFAULT {column.server_default.arg.text}" if column.server_default is not None else ""
    null = "" if column.nullable else " NOT NULL"
    conn.exec_driver_sql(f"ALTER TABLE {preparer.format_table(table)} ADD COLUMN {preparer.format_column(column)} "
                         f"{column.type.compile(dialect=conn.dialect)}{default}{null}")
