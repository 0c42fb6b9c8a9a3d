"""Persistent records of the service: jobs, their result files and saved evaluations, uploads, API keys,
idempotency keys and the versions of the measurement programs.

By default one SQLite database in WAL mode under the data directory (``omm3d.sqlite``); ``[jobstore] url`` may
name a PostgreSQL database instead, which several service instances share (:class:`Store`). The tables and their
migrations are in :mod:`service.store.schema`, one definition for both. WAL lets the SSE and listing readers run
while a job writes its progress; every state change is its own committed transaction, so a killed service
restarts with exactly the records it had, and :meth:`Store.interrupt_running` turns the jobs it was running into
``interrupted``.
"""

from __future__ import annotations

import json
import secrets
import socket
import sqlite3
import threading
import time
from contextlib import contextmanager, nullcontext
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, ContextManager, Iterable, Iterator, Mapping, TypeVar

import sqlalchemy as sa

from drivers.config import JobStoreConfig
from service.store import queries, schema

T = TypeVar("T")
DEFAULT_LEASE_S = 30.0
"""How long a claimed job stays an instance's without a heartbeat (``[jobstore] lease_s``)."""
ACTIVE_STATES = queries.ACTIVE_STATES


@dataclass
class JobRecord:
    id: str
    kind: str
    state: str
    spec: dict
    created_at: float
    started_at: float | None = None
    finished_at: float | None = None
    phase: str = "queued"
    done: int = 0
    total: int = 0
    fraction: float = 0.0
    eta_s: float | None = None
    error: str | None = None
    warnings: list[str] = field(default_factory=list)
    lane: str | None = None
    """The worker that takes it: ``hardware`` (waits for the instrument) or ``offline``."""
    program: str | None = None
    program_version: int | None = None
    program_sha256: str | None = None
    evaluation: dict | None = None
    """A program job's characteristics and overall verdict, once evaluated."""
    head: str | None = None
    """The head it was submitted for (its hardware jobs run only on the instance that owns that head)."""
    owner: str | None = None
    """The service instance that claimed it."""
    submitted_by: str | None = None
    """The actor that submitted it (:class:`AuditRecord`'s ``actor``); ``None`` before schema version 5."""

    @property
    def progress(self) -> dict:
        """The API's :class:`api_schemas.Progress` fields."""
        return {"phase": self.phase, "done": self.done, "total": self.total, "fraction": self.fraction,
                "eta_s": self.eta_s}


@dataclass
class ResultRecord:
    job_id: str
    name: str
    media_type: str
    size_bytes: int
    sha256: str
    description: str = ""


@dataclass
class EvaluationRecord:
    """One saved evaluation of a job's height map (:mod:`service.evaluations` makes the API's record of it)."""

    job_id: str
    number: int
    """1, 2 ... within the job, in the order they were made; never reused."""
    record: dict
    """Note, steps, tolerances, characteristics, verdict and what was evaluated."""
    created_at: float
    created_by: str


class TooManyEvaluations(ValueError):
    """The job keeps as many evaluations as it may (:meth:`Store.add_evaluation`'s ``most``)."""


@dataclass
class UploadRecord:
    id: str
    filename: str
    format: str
    size_bytes: int
    sha256: str
    shape: list[int]
    dtype: str
    created_at: float


@dataclass
class ProgramRecord:
    """One immutable version of a measurement program."""

    name: str
    version: int
    sha256: str
    definition: dict
    created_at: float
    source: str
    """Where it came from: ``api:KEY_ID`` or ``file:PATH``."""


@dataclass
class KeyRecord:
    id: str
    hash: str
    role: str
    label: str
    created_at: float
    revoked_at: float | None = None
    expires_at: float | None = None
    """When it stops authenticating (epoch seconds); ``None``: never."""


@dataclass
class AuditRecord:
    """One line of the audit trail."""

    seq: int
    at: float
    actor: str
    """A key id, or what acted without one: ``system`` (the service itself: start-up key, retention), ``cli``
    (``omm3d`` commands on the data directory), ``file`` (program files loaded at start)."""
    actor_label: str
    """The key's label when the line was written."""
    action: str
    target: str | None
    detail: str


SYSTEM = "system"
"""The actor of what the service does by itself."""


class StillActive(Exception):
    """A job or upload that a queued or running job needs cannot be deleted (yet)."""


class IdempotencyConflict(Exception):
    """An idempotency key was used again with a different request body."""

    def __init__(self, key: str, job_id: str) -> None:
        self.key = key
        self.job_id = job_id
        super().__init__(f"Idempotency-Key {key!r} was already used for job {job_id} with a different request")


def utc(ts: float | None) -> datetime | None:
    """A stored epoch time as the API reports it (UTC datetime)."""
    return datetime.fromtimestamp(ts, tz=timezone.utc) if ts is not None else None


def new_id(prefix: str) -> str:
    return f"{prefix}_{secrets.token_hex(6)}"


def sqlite_url(data_dir: str | Path) -> str:
    """The default job store: ``omm3d.sqlite`` in the data directory (every release's file)."""
    return sa.URL.create("sqlite", database=str(Path(data_dir) / "omm3d.sqlite")).render_as_string()


def default_instance(data_dir: str | Path) -> str:
    """This service instance's id when the configuration names none: host and data directory, which stay the same
    across restarts (so a restarted instance recognises its own running jobs) and differ between instances (one
    ``omm3d serve`` per data directory)."""
    return f"{socket.gethostname()}:{Path(data_dir).resolve()}"


def _engine(url: str) -> sa.Engine:
    """An engine whose connections are in autocommit mode: the store opens its transactions itself, so SQLite's
    write lock is taken at ``BEGIN IMMEDIATE`` and not by whichever statement writes first."""
    try:
        parsed = sa.make_url(url)
    except sa.exc.ArgumentError:
        raise ValueError(f"jobstore.url: {url!r} is not a database URL") from None
    if parsed.drivername in ("postgresql", "postgresql+psycopg"):
        # psycopg 3 (SQLAlchemy's default for a bare postgresql:// is psycopg2). A small pool: the API's threads
        # and three queue threads; pre-ping so a restarted database server costs one retry, not failed requests.
        return sa.create_engine(parsed.set(drivername="postgresql+psycopg"), isolation_level="AUTOCOMMIT",
                                pool_size=8, max_overflow=8, pool_pre_ping=True)
    if parsed.drivername != "sqlite" or not parsed.database:
        raise ValueError(f"jobstore.url: {url!r} is neither sqlite:///FILE nor postgresql://...")
    Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
    engine = sa.create_engine(parsed, isolation_level="AUTOCOMMIT", poolclass=sa.pool.StaticPool,
                              connect_args={"check_same_thread": False, "timeout": 10.0})
    sa.event.listen(engine, "connect", _sqlite_pragmas)
    return engine


def _sqlite_pragmas(dbapi_connection: sqlite3.Connection, _record: object) -> None:
    # WAL lets the SSE and listing readers run while a job writes its progress. NORMAL is durable against a crash
    # of the process (what the restart test does); only power loss can drop the last transactions, and then the
    # job is re-reported from the files on disk at worst.
    for pragma in ("journal_mode=WAL", "synchronous=NORMAL", "foreign_keys=ON"):
        dbapi_connection.execute(f"PRAGMA {pragma}")


_COMPILED: dict[tuple, queries.Compiled] = {}
"""Every statement compiled so far, by dialect and server version, name and shape: once per process (compiling
one takes milliseconds, which a store opened for one command would pay for every statement)."""
MIGRATION_LOCK = 0x6F6D6D3364
"""The PostgreSQL advisory lock under which an instance migrates the shared database ("omm3d" in ASCII)."""


class Store:
    """Thread-safe access to the job store at ``url`` (``None``: :func:`sqlite_url` of ``data_dir``).

    SQLite: one connection under one lock (the writes are small and few). PostgreSQL: a connection pool; several
    instances share the database, each claiming jobs for its ``head`` (the head this instance submits hardware jobs
    for) under its ``instance`` id, with leases that :meth:`heartbeat` renews.
    """

    def __init__(self, data_dir: str | Path, url: str | None = None, *, head: str = schema.DEFAULT_HEAD,
                 instance: str | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.head = head
        self.instance = instance or default_instance(self.data_dir)
        self._engine = _engine(url or sqlite_url(self.data_dir))
        self.backend = self._engine.dialect.name
        """``sqlite`` or ``postgresql``."""
        self._dbapi = self._engine.dialect.dbapi
        self._dialect_key = (self._engine.dialect.name, self._engine.dialect.server_version_info)
        self._lock = threading.RLock()
        self._conn = self._engine.connect() if self.backend == "sqlite" else None
        self._sqlite = _Db(self, self._conn.connection.dbapi_connection) if self._conn is not None else None
        with self._connect_for_migration() as conn:
            conn.exec_driver_sql("BEGIN IMMEDIATE" if self.backend == "sqlite" else "BEGIN")
            try:
                if self.backend == "postgresql":
                    conn.execute(sa.select(sa.func.pg_advisory_xact_lock(MIGRATION_LOCK)))
                schema.migrate(conn)
                moved = schema.evaluations_from_files(conn, self.data_dir)
            except BaseException:
                conn.exec_driver_sql("ROLLBACK")
                raise
            conn.exec_driver_sql("COMMIT")
        for path in moved:  # only now: until the commit, the files are the evaluations' one copy
            path.unlink(missing_ok=True)
        for folder in {path.parent for path in moved}:
            if not any(folder.iterdir()):
                folder.rmdir()
        # Rows as mappings made by the drivers themselves (C code), once SQLAlchemy no longer reads from them.
        if self._sqlite is not None:
            self._sqlite.raw.row_factory = sqlite3.Row
        else:
            from psycopg.rows import dict_row
            self._row_factory = dict_row

    def _connect_for_migration(self) -> ContextManager[sa.Connection]:
        if self._conn is not None:
            return nullcontext(self._conn)
        try:
            return self._engine.connect()
        except sa.exc.OperationalError as exc:  # the server's answer, without SQLAlchemy's wrapping
            self._engine.dispose()
            raise ValueError(f"jobstore.url: cannot connect to the database: {str(exc.orig).strip()}") from None

    @classmethod
    def configured(cls, data_dir: str | Path, config: JobStoreConfig) -> "Store":
        """The store a service instance opens for its configuration's ``[jobstore]``."""
        return cls(data_dir, config.url, head=config.head, instance=config.instance)

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
            self._engine.dispose()

    @contextmanager
    def _connection(self) -> Iterator["_Db"]:
        if self._sqlite is not None:
            with self._lock:
                yield self._sqlite
            return
        raw = self._engine.raw_connection()
        raw.driver_connection.row_factory = self._row_factory
        try:
            yield _Db(self, raw.driver_connection)
        except self._dbapi.OperationalError:
            raw.invalidate()  # the server went away: the pool opens a new connection next time
            raise
        finally:
            raw.close()

    def _transaction(self) -> "_Tx":
        """``BEGIN`` (SQLite: ``IMMEDIATE``, the write lock at once) ... ``COMMIT``; ``ROLLBACK`` on error."""
        return _Tx(self)

    def _retrying(self, work: Callable[["_Db"], T]) -> T:
        """``work`` in a transaction, once more if it broke a unique key: on PostgreSQL another instance may insert
        the same key between this one's read and write; the second time the read finds it."""
        try:
            with self._transaction() as db:
                return work(db)
        except self._dbapi.IntegrityError:
            with self._transaction() as db:
                return work(db)

    def _statement(self, name: str, *shape: object) -> queries.Compiled:
        key = (self._dialect_key, name, *shape)
        compiled = _COMPILED.get(key)
        if compiled is None:
            compiled = _COMPILED[key] = queries.Compiled(
                queries.STATEMENTS[name](self._engine.dialect, *shape), self._engine.dialect)
        return compiled

    def _rows(self, name: str, /, *shape: object, **values: object) -> list[Mapping]:
        if self._sqlite is not None:  # the frequent case without the context manager's cost (a third of the time)
            with self._lock:
                return self._sqlite.rows(name, *shape, **values)
        with self._connection() as db:
            return db.rows(name, *shape, **values)

    def _run(self, name: str, /, *shape: object, **values: object) -> int:
        if self._sqlite is not None:
            with self._lock:
                return self._sqlite.run(name, *shape, **values)
        with self._connection() as db:
            return db.run(name, *shape, **values)

    # -- jobs ------------------------------------------------------------------------------------------------
    def create_job(self, kind: str, spec: dict, *, lane: str | None = None,
                   program: ProgramRecord | None = None, idempotency: tuple[str, str, str] | None = None,
                   head: str | None = None, actor: str | None = None) -> tuple[JobRecord, bool]:
        """Insert a queued job; with ``idempotency=(scope, key, request_hash)`` a repeat returns the first job.

        ``lane`` is the worker that takes it (:meth:`claim_next`); ``head`` the head it is for (default: this
        store's); ``program`` the program version a ``program`` job runs (its name, version and hash are kept on
        the job). Returns the job and whether it was created now. Raises :class:`IdempotencyConflict` when the
        key was used with a different request. Keys are unique across every instance sharing the database.
        ``actor`` is who submits it (``submitted_by``, and the audit line written with it).
        """
        def work(db: _Db) -> tuple[JobRecord, bool]:
            if idempotency is not None:
                scope, key, request_hash = idempotency
                row = db.row("idempotency", scope=scope, key_=key)
                if row is not None:
                    if row["request_hash"] != request_hash:
                        raise IdempotencyConflict(key, row["job_id"])
                    return db.job(row["job_id"]), False
            job = JobRecord(id=new_id("j"), kind=kind, state="queued", spec=spec, created_at=time.time(), lane=lane,
                            head=head or self.head, submitted_by=actor)
            if program is not None:
                job.program, job.program_version, job.program_sha256 = program.name, program.version, program.sha256
            db.run("insert_job", v_id=job.id, v_kind=kind, v_state=job.state, v_spec=json.dumps(spec),
                   v_created_at=job.created_at, v_lane=lane, v_program=job.program,
                   v_program_version=job.program_version, v_program_sha256=job.program_sha256, v_head=job.head,
                   v_submitted_by=actor)
            if actor is not None:
                db.audit(actor, "job.submitted", job.id, kind if job.program is None else
                         f"{kind} {job.program} v{job.program_version}")
            if idempotency is not None:
                db.run("insert_idempotency", v_scope=scope, v_key=key, v_request_hash=request_hash, v_job_id=job.id,
                       v_created_at=job.created_at)
            return job, True
        return self._retrying(work)

    def job(self, job_id: str) -> JobRecord | None:
        rows = self._rows("job", job_id=job_id)
        return _job_of(rows[0]) if rows else None

    def list_jobs(self, states: Iterable[str] = (), kind: str | None = None, limit: int = 50, offset: int = 0,
                  program: str | None = None) -> tuple[list[JobRecord], int]:
        """Newest first; ``program``: only the runs of that program."""
        states = list(states)
        shape = (len(states), bool(kind), bool(program))
        values = {**queries.numbered("state", states), "kind": kind, "program": program}
        with self._connection() as db:
            total = db.row("list_jobs", *shape, True, **values)
            rows = db.rows("list_jobs", *shape, False, **values, limit=limit, offset=offset)
        return [_job_of(r) for r in rows], total["n"]

    def claim_next(self, kinds: Iterable[str] = (), *, lane: str | None = None, head: str | None = None,
                   lease_s: float = DEFAULT_LEASE_S) -> JobRecord | None:
        """Atomically move the oldest queued job of ``lane`` (or of one of ``kinds``), and of ``head`` if given, to
        running, owned by this instance with a lease of ``lease_s``, and return it. Instances sharing a database
        claim different jobs."""
        kinds = list(kinds)
        rows = self._rows("claim", None if lane is not None else len(kinds), head is not None, lane=lane,
                          head=head, now_s=time.time(), owner=self.instance, lease_s=lease_s,
                          **queries.numbered("kind", kinds))
        return _job_of(rows[0]) if rows else None

    def set_progress(self, job_id: str, phase: str, done: int, total: int, fraction: float,
                     eta_s: float | None = None) -> None:
        self._run("set_job", *_PROGRESS, job_id=job_id, v_phase=phase, v_done=done, v_total=total,
                  v_fraction=fraction, v_eta_s=eta_s)

    def set_phase(self, job_id: str, phase: str) -> None:
        """The job's phase alone, its counts as the step last reported them."""
        self._run("set_job", "phase", job_id=job_id, v_phase=phase)

    def add_warning(self, job_id: str, message: str) -> None:
        with self._transaction() as db:
            warnings = [*db.job(job_id).warnings, message]
            db.run("set_job", "warnings", job_id=job_id, v_warnings=json.dumps(warnings))

    def finish(self, job_id: str, state: str, error: str | None = None,
               from_states: tuple[str, ...] = ACTIVE_STATES, *, as_owner: bool = False) -> JobRecord:
        """Move a job in one of ``from_states`` to a final state. A job already finished keeps its first outcome.

        ``as_owner``: this instance becomes the job's owner too, for a queued job it ends itself (a cancel): the
        other instances then relay that end to their event streams (:meth:`remote_jobs`) as they relay the ends
        of the jobs it runs."""
        with self._transaction() as db:
            db.run("finish", len(from_states), as_owner, job_id=job_id, to_state=state, error_=error,
                   now_s=time.time(), owner=self.instance, **queries.numbered("from", list(from_states)))
            return db.job(job_id)

    def request_cancel(self, job_id: str) -> JobRecord:
        """Ask the instance running ``job_id`` to stop it (its :meth:`heartbeat` reports the request)."""
        with self._transaction() as db:
            db.run("request_cancel", job_id=job_id)
            return db.job(job_id)

    def interrupt_running(self) -> list[str]:
        """At start-up: the jobs this instance was running before it stopped (and any that no instance owns, from a
        release before owners) become ``interrupted``; so do other instances' jobs whose lease expired (see
        :meth:`interrupt_expired`). Returns their ids."""
        own = self._rows("interrupt_own", owner=self.instance, now_s=time.time())
        return [*(r["id"] for r in own), *self.interrupt_expired()]

    def interrupt_expired(self) -> list[str]:
        """Running jobs whose instance stopped renewing their lease (it crashed, or lost the database) become
        ``interrupted``, whichever instance notices. Returns their ids."""
        return [r["id"] for r in self._rows("interrupt_expired", now_s=time.time())]

    def remote_jobs(self, finished_since: float) -> list[JobRecord]:
        """The jobs other instances run now, or finished since ``finished_since`` (epoch seconds)."""
        return [_job_of(r) for r in self._rows("remote_jobs", owner=self.instance, since=finished_since)]

    def heartbeat(self, lease_s: float = DEFAULT_LEASE_S) -> tuple[set[str], set[str]]:
        """Renew the leases of this instance's running jobs and heads for ``lease_s`` (those past half of it).

        Returns the ids of the jobs this instance holds (one it runs that is missing from them is no longer its to
        run) and of those among them that someone asked to cancel (:meth:`request_cancel`).
        """
        with self._transaction() as db:
            for name in ("renew_jobs", "renew_heads"):
                db.run(name, owner=self.instance, lease_s=lease_s, half_s=lease_s / 2)
            rows = db.rows("owned_jobs", owner=self.instance)
        return {r["id"] for r in rows}, {r["id"] for r in rows if r["cancel_requested"]}

    def claim_head(self, head: str, lease_s: float = DEFAULT_LEASE_S) -> str | None:
        """Make this instance the one that runs ``head``'s hardware jobs, unless another instance holds it with a
        lease not yet expired: then returns that instance's id."""
        def work(db: _Db) -> str | None:
            row = db.row("head", head=head)
            if row is not None and row["instance"] != self.instance and not row["expired"]:
                return row["instance"]
            db.run("take_head", row is None, head=head, owner=self.instance, lease_s=lease_s)
            return None
        return self._retrying(work)

    def release_head(self, head: str) -> None:
        self._run("release_head", head=head, owner=self.instance)

    def set_evaluation(self, job_id: str, evaluation: dict) -> None:
        self._run("set_job", "evaluation", job_id=job_id, v_evaluation=json.dumps(evaluation))

    # -- programs --------------------------------------------------------------------------------------------
    def add_program_version(self, name: str, sha256: str, definition: dict, source: str
                            ) -> tuple[ProgramRecord, bool]:
        """Make ``definition`` the current version of program ``name``, unless its hash is the current one's.

        Returns the current version and whether it was created now (versions count from 1 and never change). A new
        version is audited as its ``source`` says: ``api:KEY_ID`` by that key, ``file:PATH`` by ``file``.
        """
        def work(db: _Db) -> tuple[ProgramRecord, bool]:
            current = db.program(name, None)
            if current is not None and current.sha256 == sha256:
                return current, False
            record = ProgramRecord(name=name, version=(current.version if current else 0) + 1, sha256=sha256,
                                   definition=definition, created_at=time.time(), source=source)
            db.run("insert_program", **_values({**asdict(record), "definition": json.dumps(definition)}))
            kind, _, where = source.partition(":")
            db.audit(where if kind == "api" else kind, "program.created" if record.version == 1 else
                     "program.changed", f"{name}/{record.version}", f"sha256 {sha256[:12]}" + (
                         f" from {where}" if kind != "api" else ""))
            return record, True
        return self._retrying(work)

    def program(self, name: str, version: int | None = None) -> ProgramRecord | None:
        """Version ``version`` of program ``name``, or its current (newest) version."""
        with self._connection() as db:
            return db.program(name, version)

    def programs(self) -> list[ProgramRecord]:
        """The current version of every program, by name."""
        return [_program_of(r) for r in self._rows("programs")]

    def program_versions(self, name: str) -> list[ProgramRecord]:
        """Every version of program ``name``, oldest first."""
        return [_program_of(r) for r in self._rows("program_versions", name=name)]

    # -- results ---------------------------------------------------------------------------------------------
    def add_result(self, result: ResultRecord) -> None:
        """List a result file of a job; one written again under the same name replaces its record."""
        self._run("add_result", **_values(asdict(result)))

    def results(self, job_id: str) -> list[ResultRecord]:
        return [ResultRecord(**r) for r in self._rows("results", job_id=job_id)]

    # -- saved evaluations -----------------------------------------------------------------------------------
    def add_evaluation(self, job_id: str, record: dict, created_by: str, *, most: int) -> EvaluationRecord | None:
        """Keep ``record`` as the job's next evaluation, numbered after its last one, made now by ``created_by``.

        The job's row is locked for the transaction, so saves through different instances take different numbers.
        ``None`` if there is no such job (deleted meanwhile); :class:`TooManyEvaluations` once it keeps ``most``.
        """
        with self._transaction() as db:
            if db.row("lock_job", job_id=job_id) is None:
                return None
            number = db.row("last_evaluation", job_id=job_id)["n"] + 1
            if number > most:
                raise TooManyEvaluations(f"job {job_id} already keeps {most} evaluations")
            saved = EvaluationRecord(job_id, number, record, time.time(), created_by)
            db.run("insert_evaluation", **_values({**asdict(saved), "record": json.dumps(record)}))
            return saved

    def evaluations(self, job_id: str) -> list[EvaluationRecord]:
        """The job's saved evaluations, oldest first."""
        return [_evaluation_of(r) for r in self._rows("evaluations", False, job_id=job_id)]

    def evaluation(self, job_id: str, number: int) -> EvaluationRecord | None:
        rows = self._rows("evaluations", True, job_id=job_id, number=number)
        return _evaluation_of(rows[0]) if rows else None

    # -- uploads ---------------------------------------------------------------------------------------------
    def add_upload(self, upload: UploadRecord) -> None:
        self._run("insert_upload", **_values({**asdict(upload), "shape": json.dumps(upload.shape)}))

    # -- deletion and retention ------------------------------------------------------------------------------
    def delete_job(self, job_id: str, actor: str, detail: str = "", *, dry_run: bool = False) -> JobRecord | None:
        """Delete a finished job's record, its result list, saved evaluations and idempotency keys, and audit it, in
        one transaction; ``None`` if there is no such job. The caller deletes its files after this returns (a crash
        in between leaves files without a record, which :func:`service.retention.sweep_orphans` removes at the next
        start).

        Raises :class:`StillActive` for a queued or running job, or one that a queued or running ``reprocess``
        reads the raw data of. ``dry_run``: the same checks, nothing deleted.
        """
        with self._transaction() as db:
            job = db.job(job_id)
            if job is None:
                return None
            if job.state in ACTIVE_STATES:
                raise StillActive(f"job {job_id} is {job.state}; cancel it first")
            db.check_unused(job_id, "job")
            if dry_run:
                return job
            # The evaluations after the job: on PostgreSQL the job's DELETE waits for a save that holds its row,
            # and the next statement then sees that save's evaluation.
            for name in ("delete_results", "delete_idempotency", "delete_job", "delete_evaluations"):
                db.run(name, id_=job_id)
            db.audit(actor, "job.deleted", job_id, detail or f"{job.kind}, {job.state}")
            return job

    def delete_upload(self, upload_id: str, actor: str, detail: str = "", *, dry_run: bool = False
                      ) -> UploadRecord | None:
        """As :meth:`delete_job` for an upload; :class:`StillActive` while a queued or running job reads it."""
        with self._transaction() as db:
            row = db.row("upload", id_=upload_id)
            if row is None:
                return None
            db.check_unused(upload_id, "upload")
            if not dry_run:
                db.run("delete_upload", id_=upload_id)
                db.audit(actor, "upload.deleted", upload_id, detail or row["filename"])
            return UploadRecord(**{**row, "shape": json.loads(row["shape"])})

    def finished_before(self, before: float) -> list[str]:
        """The ids of this instance's jobs (or no instance's) that finished before ``before`` (epoch seconds),
        oldest first."""
        return [r["id"] for r in self._rows("old_jobs", before=before, owner=self.instance)]

    def check_unused(self, ident: str, what: str) -> None:
        """:class:`StillActive` if a queued or running job reads the ``job`` (reprocess) or ``upload`` ``ident``."""
        with self._connection() as db:
            db.check_unused(ident, what)

    def uploaded_before(self, before: float) -> list[str]:
        """The ids of the uploads made before ``before`` (epoch seconds), oldest first."""
        return [r["id"] for r in self._rows("old_uploads", before=before)]

    # -- audit trail -----------------------------------------------------------------------------------------
    def record(self, actor: str, action: str, target: str | None = None, detail: str = "") -> None:
        """An audit line for a change the store does not make itself (a software stop, a reconnect ...)."""
        with self._transaction() as db:
            db.audit(actor, action, target, detail)

    def audit_trail(self, *, since: float | None = None, actor: str | None = None, action: str | None = None,
                    limit: int = 50, offset: int = 0) -> tuple[list[AuditRecord], int]:
        """Newest first, from ``since`` (epoch seconds) on; with the total count of the lines that match."""
        shape = (since is not None, actor is not None, action is not None)
        values = {"since": since, "actor": actor, "action": action}
        with self._connection() as db:
            total = db.row("audit", *shape, True, **values)
            rows = db.rows("audit", *shape, False, **values, limit=limit, offset=offset)
        return [AuditRecord(**r) for r in rows], total["n"]

    def upload(self, upload_id: str) -> UploadRecord | None:
        rows = self._rows("upload", id_=upload_id)
        return UploadRecord(**{**rows[0], "shape": json.loads(rows[0]["shape"])}) if rows else None

    # -- API keys --------------------------------------------------------------------------------------------
    def add_key(self, key: KeyRecord, actor: str = SYSTEM) -> None:
        expiry = "" if key.expires_at is None else f", expires {utc(key.expires_at).isoformat()}"
        with self._transaction() as db:
            db.run("insert_key", **_values(asdict(key)))
            db.audit(actor, "key.created", key.id, f"{key.role} {key.label!r}{expiry}")

    def key(self, key_id: str) -> KeyRecord | None:
        rows = self._rows("key", id_=key_id)
        return KeyRecord(**rows[0]) if rows else None

    def keys(self) -> list[KeyRecord]:
        return [KeyRecord(**r) for r in self._rows("keys")]

    def revoke_key(self, key_id: str, actor: str = SYSTEM) -> bool:
        with self._transaction() as db:
            revoked = db.run("revoke_key", id_=key_id, now_s=time.time()) == 1
            if revoked:
                db.audit(actor, "key.revoked", key_id)
            return revoked


_PROGRESS = ("phase", "done", "total", "fraction", "eta_s")


class _Tx:
    """:meth:`Store._transaction` (a class: a generator's context manager costs as much as the statements)."""

    def __init__(self, store: Store) -> None:
        self._store = store
        self._connection = store._connection()

    def __enter__(self) -> "_Db":
        self._db = self._connection.__enter__()
        try:
            self._db.raw.execute("BEGIN IMMEDIATE" if self._store.backend == "sqlite" else "BEGIN")
        except BaseException as exc:
            self._connection.__exit__(type(exc), exc, exc.__traceback__)
            raise
        return self._db

    def __exit__(self, exc_type: type | None, exc: BaseException | None, tb: object) -> None:
        try:
            self._db.raw.execute("ROLLBACK" if exc_type is not None else "COMMIT")
        finally:
            self._connection.__exit__(exc_type, exc, tb)


class _Db:
    """One DBAPI connection of a store (sqlite3's or psycopg's own), running its compiled statements by name."""

    def __init__(self, store: Store, raw: object) -> None:
        self.store = store
        self.raw = raw

    def _execute(self, name: str, shape: tuple, values: dict):
        compiled = self.store._statement(name, *shape)
        return self.raw.execute(compiled.sql, compiled.parameters(values))

    def rows(self, name: str, /, *shape: object, **values: object) -> list[Mapping]:
        return self._execute(name, shape, values).fetchall()

    def row(self, name: str, /, *shape: object, **values: object) -> Mapping | None:
        rows = self.rows(name, *shape, **values)
        return rows[0] if rows else None

    def run(self, name: str, /, *shape: object, **values: object) -> int:
        """Runs a statement that returns no rows; returns how many rows it changed."""
        return self._execute(name, shape, values).rowcount

    def job(self, job_id: str) -> JobRecord | None:
        row = self.row("job", job_id=job_id)
        return _job_of(row) if row is not None else None

    def program(self, name: str, version: int | None) -> ProgramRecord | None:
        row = self.row("program", version is None, name=name, version=version)
        return _program_of(row) if row is not None else None

    def audit(self, actor: str, action: str, target: str | None, detail: str = "") -> None:
        """Append an audit line in this transaction; a key's label is looked up as it is now."""
        self.run("insert_audit", v_at=time.time(), v_actor=actor, v_action=action, v_target=target, v_detail=detail)

    def check_unused(self, ident: str, what: str) -> None:
        """:class:`StillActive` if a queued or running job reads the ``job`` (reprocess) or ``upload`` ``ident``."""
        for row in self.rows("active_specs", **queries.numbered("state", list(ACTIVE_STATES))):
            if json.loads(row["spec"]).get(what) == ident:
                raise StillActive(f"{what} {ident} is read by job {row['id']}, which has not finished")


def _values(record: dict) -> dict:
    """A record's fields as the ``v_``-named parameters of an insert (:mod:`service.store.queries`)."""
    return {f"v_{name}": value for name, value in record.items()}


def _job_of(row: Mapping) -> JobRecord:
    data = dict(row)
    for internal in ("seq", "lease_until", "cancel_requested"):
        data.pop(internal)
    data["spec"] = json.loads(data["spec"])
    data["warnings"] = json.loads(data["warnings"])
    data["evaluation"] = json.loads(data["evaluation"]) if data["evaluation"] is not None else None
    return JobRecord(**data)


def _evaluation_of(row: Mapping) -> EvaluationRecord:
    return EvaluationRecord(**{**row, "record": json.loads(row["record"])})


def _program_of(row: Mapping) -> ProgramRecord:
    return ProgramRecord(**{**row, "definition": json.loads(row["definition"])})
