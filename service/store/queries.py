"""The store's statements, written once in SQLAlchemy Core and compiled once per backend into the SQL text its DBAPI
driver runs directly.

Compiled once and run on the driver's cursor because SQLAlchemy's execution path (cache key, parameter and row
processing) costs several times what SQLite takes to run these statements (bench/bench_store.py measured 3-12x
per operation); the types involved (text, integers, floats, NULL) need no conversion by SQLAlchemy. A statement's
shape (how many states an ``IN`` lists, which filters a listing has) is part of its key, so every variant is
compiled once too; its values are bind parameters named here.
"""

from __future__ import annotations

from typing import Callable

import sqlalchemy as sa
from sqlalchemy.dialects import postgresql, sqlite

from service.store.schema import (api_keys, audit, db_now, evaluations, heads, idempotency, jobs, programs, results,
                                  uploads)

ACTIVE_STATES = ("queued", "running")
RESTART_ERROR = "the service stopped while the job was running; raw data gathered so far is kept"


class Compiled:
    """One statement's SQL for a dialect, and how a dict of values becomes the driver's parameters."""

    def __init__(self, statement: sa.Executable, dialect: sa.Dialect) -> None:
        compiled = statement.compile(dialect=dialect)
        self.sql = compiled.string
        self._constants = {k: v for k, v in compiled.params.items() if v is not None}
        # qmark (SQLite): the parameters' names in order; pyformat (psycopg): None, the driver takes the dict.
        self._order = compiled.positiontup
        self._fixed = bool(self._constants)

    def parameters(self, values: dict) -> dict | list:
        if self._order is None:
            return {**self._constants, **values} if self._fixed else values
        if self._fixed:
            values = {**self._constants, **values}
        return [values[name] for name in self._order]


def one_of(column: sa.ColumnElement, name: str, count: int) -> sa.ColumnElement[bool]:
    """``column IN (:name0, :name1, ...)``: a fixed number of parameters, so the statement compiles once."""
    return column.in_([sa.bindparam(f"{name}{i}") for i in range(count)])


def numbered(name: str, values: list) -> dict:
    """The values of :func:`one_of`'s parameters."""
    return {f"{name}{i}": value for i, value in enumerate(values)}


def _p(name: str) -> sa.BindParameter:
    return sa.bindparam(name)


def _job(dialect: sa.Dialect) -> sa.Executable:
    return sa.select(jobs).where(jobs.c.id == _p("job_id"))


def _set_job(dialect: sa.Dialect, *columns: str) -> sa.Executable:
    return jobs.update().where(jobs.c.id == _p("job_id")).values({c: _p(f"v_{c}") for c in columns})


def _insert_job(dialect: sa.Dialect) -> sa.Executable:
    return jobs.insert().values({c: _p(f"v_{c}") for c in (
        "id", "kind", "state", "spec", "created_at", "lane", "program", "program_version", "program_sha256",
        "head", "submitted_by")})


def _idempotency(dialect: sa.Dialect) -> sa.Executable:
    return sa.select(idempotency.c.request_hash, idempotency.c.job_id).where(
        idempotency.c.scope == _p("scope"), idempotency.c.key == _p("key_"))


def _insert(table: sa.Table) -> Callable[[sa.Dialect], sa.Executable]:
    return lambda dialect: table.insert().values({c.name: _p(f"v_{c.name}") for c in table.columns})


def _list_jobs(dialect: sa.Dialect, n_states: int, kind: bool, program: bool, count: bool) -> sa.Executable:
    where = [one_of(jobs.c.state, "state", n_states)] if n_states else []
    if kind:
        where.append(jobs.c.kind == _p("kind"))
    if program:
        where.append(jobs.c.program == _p("program"))
    return _page(jobs, where, count)


def _page(table: sa.Table, where: list, count: bool) -> sa.Executable:
    """A listing's count, or one page of it newest first (by ``seq``)."""
    if count:
        return sa.select(sa.func.count().label("n")).select_from(table).where(*where)
    return sa.select(table).where(*where).order_by(table.c.seq.desc()).limit(_p("limit")).offset(_p("offset"))


def _claim(dialect: sa.Dialect, n_kinds: int | None, head: bool) -> sa.Executable:
    # One statement: the oldest job is picked FOR UPDATE SKIP LOCKED on PostgreSQL, so instances claiming at once
    # take different jobs instead of waiting for each other; SQLite runs one writer at a time anyway.
    where = [jobs.c.state == "queued", jobs.c.lane == _p("lane") if n_kinds is None else
             one_of(jobs.c.kind, "kind", n_kinds)]
    if head:
        where.append(jobs.c.head == _p("head"))
    oldest = (sa.select(jobs.c.id).where(*where).order_by(jobs.c.seq).limit(1)
              .with_for_update(skip_locked=True).scalar_subquery())
    return jobs.update().where(jobs.c.id == oldest, jobs.c.state == "queued").values(
        state="running", started_at=_p("now_s"), owner=_p("owner"), lease_until=db_now(dialect) + _p("lease_s"),
        cancel_requested=0).returning(*jobs.c)


def _finish(dialect: sa.Dialect, n_states: int, as_owner: bool = False) -> sa.Executable:
    values = {"state": _p("to_state"), "error": _p("error_"), "finished_at": _p("now_s")}
    if as_owner:
        values["owner"] = _p("owner")
    return jobs.update().where(jobs.c.id == _p("job_id"), one_of(jobs.c.state, "from", n_states)).values(values)


def _request_cancel(dialect: sa.Dialect) -> sa.Executable:
    return jobs.update().where(jobs.c.id == _p("job_id"), jobs.c.state == "running").values(cancel_requested=1)


def _interrupt_own(dialect: sa.Dialect) -> sa.Executable:
    return jobs.update().where(jobs.c.state == "running", sa.or_(jobs.c.owner == _p("owner"), jobs.c.owner.is_(
        None))).values(state="interrupted", finished_at=_p("now_s"), error=RESTART_ERROR).returning(jobs.c.id)


def _interrupt_expired(dialect: sa.Dialect) -> sa.Executable:
    error = (sa.literal("the service instance ") + sa.func.coalesce(jobs.c.owner, "") +
             sa.literal(" running the job stopped renewing its lease; raw data gathered so far is kept"))
    return (jobs.update().where(jobs.c.state == "running", jobs.c.lease_until < db_now(dialect))
            .values(state="interrupted", finished_at=_p("now_s"), error=error).returning(jobs.c.id))


def _remote_jobs(dialect: sa.Dialect) -> sa.Executable:
    others = jobs.c.owner != _p("owner")
    return sa.union_all(sa.select(jobs).where(jobs.c.state == "running", others),
                        sa.select(jobs).where(jobs.c.finished_at >= _p("since"), others))


def _renew(table: sa.Table, owner: sa.Column, *where: sa.ColumnElement[bool]
           ) -> Callable[[sa.Dialect], sa.Executable]:
    # Only leases past their first half: an idle instance then writes its head's lease once per half lease (an
    # embedded PC's SSD sees a page every 15 s, not every heartbeat), a running job's as often.
    return lambda dialect: table.update().where(
        owner == _p("owner"), *where, table.c.lease_until < db_now(dialect) + _p("half_s")).values(
        lease_until=db_now(dialect) + _p("lease_s"))


def _owned_jobs(dialect: sa.Dialect) -> sa.Executable:
    return sa.select(jobs.c.id, jobs.c.cancel_requested).where(jobs.c.owner == _p("owner"), jobs.c.state == "running")


def _head(dialect: sa.Dialect) -> sa.Executable:
    return sa.select(heads.c.instance, (heads.c.lease_until < db_now(dialect)).label("expired")).where(
        heads.c.head == _p("head")).with_for_update()


def _take_head(dialect: sa.Dialect, new: bool) -> sa.Executable:
    values = {"instance": _p("owner"), "lease_until": db_now(dialect) + _p("lease_s")}
    if new:
        return heads.insert().values(head=_p("head"), **values)
    return heads.update().where(heads.c.head == _p("head")).values(**values)


def _release_head(dialect: sa.Dialect) -> sa.Executable:
    return heads.delete().where(heads.c.head == _p("head"), heads.c.instance == _p("owner"))


def _program(dialect: sa.Dialect, newest: bool) -> sa.Executable:
    query = sa.select(programs).where(programs.c.name == _p("name"))
    return (query.order_by(programs.c.version.desc()).limit(1) if newest else
            query.where(programs.c.version == _p("version")))


def _programs(dialect: sa.Dialect) -> sa.Executable:
    newest = sa.select(programs.c.name, sa.func.max(programs.c.version).label("version")).group_by(
        programs.c.name).subquery()
    return sa.select(programs).join(newest, sa.and_(programs.c.name == newest.c.name,
                                                    programs.c.version == newest.c.version)).order_by(programs.c.name)


def _program_versions(dialect: sa.Dialect) -> sa.Executable:
    return sa.select(programs).where(programs.c.name == _p("name")).order_by(programs.c.version)


def _add_result(dialect: sa.Dialect) -> sa.Executable:
    # The two dialects' INSERT ... ON CONFLICT DO UPDATE are the same construct; a result file written again under
    # its name replaces the record.
    insert = postgresql.insert if dialect.name == "postgresql" else sqlite.insert
    statement = insert(results).values({c.name: _p(f"v_{c.name}") for c in results.columns})
    return statement.on_conflict_do_update(index_elements=["job_id", "name"], set_={
        name: statement.excluded[name] for name in ("media_type", "size_bytes", "sha256", "description")})


def _results(dialect: sa.Dialect) -> sa.Executable:
    return sa.select(results).where(results.c.job_id == _p("job_id")).order_by(results.c.name)


def _lock_job(dialect: sa.Dialect) -> sa.Executable:
    # FOR UPDATE on PostgreSQL: the saves of one job's evaluations take their numbers one after the other, across
    # instances, and a deletion of the job waits for a save under way (SQLite: BEGIN IMMEDIATE serialises anyway).
    return sa.select(jobs.c.id).where(jobs.c.id == _p("job_id")).with_for_update()


def _last_evaluation(dialect: sa.Dialect) -> sa.Executable:
    return sa.select(sa.func.coalesce(sa.func.max(evaluations.c.number), 0).label("n")).where(
        evaluations.c.job_id == _p("job_id"))


def _evaluations(dialect: sa.Dialect, one: bool) -> sa.Executable:
    query = sa.select(evaluations).where(evaluations.c.job_id == _p("job_id"))
    return query.where(evaluations.c.number == _p("number")) if one else query.order_by(evaluations.c.number)


def _by_id(table: sa.Table) -> Callable[[sa.Dialect], sa.Executable]:
    return lambda dialect: sa.select(table).where(table.c.id == _p("id_"))


def _keys(dialect: sa.Dialect) -> sa.Executable:
    return sa.select(api_keys).order_by(api_keys.c.created_at)


def _revoke_key(dialect: sa.Dialect) -> sa.Executable:
    return api_keys.update().where(api_keys.c.id == _p("id_"), api_keys.c.revoked_at.is_(None)).values(
        revoked_at=_p("now_s"))


def _insert_audit(dialect: sa.Dialect) -> sa.Executable:
    # The key's label as it is now, looked up in the same statement: one statement less per audited change.
    label = sa.select(api_keys.c.label).where(api_keys.c.id == _p("v_actor")).scalar_subquery()
    return audit.insert().values({**{c: _p(f"v_{c}") for c in ("at", "actor", "action", "target", "detail")},
                                  "actor_label": sa.func.coalesce(label, "")})


def _audit(dialect: sa.Dialect, since: bool, actor: bool, action: bool, count: bool) -> sa.Executable:
    where = []
    if since:
        where.append(audit.c.at >= _p("since"))
    if actor:
        where.append(audit.c.actor == _p("actor"))
    if action:
        where.append(audit.c.action == _p("action"))
    return _page(audit, where, count)


def _active_specs(dialect: sa.Dialect) -> sa.Executable:
    return sa.select(jobs.c.id, jobs.c.spec).where(one_of(jobs.c.state, "state", len(ACTIVE_STATES)))


def _delete_where(table: sa.Table, column: str) -> Callable[[sa.Dialect], sa.Executable]:
    return lambda dialect: table.delete().where(table.c[column] == _p("id_"))


def _old_jobs(dialect: sa.Dialect) -> sa.Executable:
    # Finished jobs only (a queued or running one has no finished_at), of this instance or of none (cancelled
    # before any ran them): another instance's files are in its own data directory, for its own retention.
    return sa.select(jobs.c.id).where(jobs.c.finished_at < _p("before"), sa.or_(
        jobs.c.owner == _p("owner"), jobs.c.owner.is_(None))).order_by(jobs.c.finished_at)


def _old_uploads(dialect: sa.Dialect) -> sa.Executable:
    return sa.select(uploads.c.id).where(uploads.c.created_at < _p("before")).order_by(uploads.c.created_at)


STATEMENTS: dict[str, Callable[..., sa.Executable]] = {
    "job": _job, "set_job": _set_job, "insert_job": _insert_job, "idempotency": _idempotency,
    "insert_idempotency": _insert(idempotency), "list_jobs": _list_jobs, "claim": _claim, "finish": _finish,
    "request_cancel": _request_cancel, "interrupt_own": _interrupt_own, "interrupt_expired": _interrupt_expired,
    "remote_jobs": _remote_jobs, "renew_jobs": _renew(jobs, jobs.c.owner, jobs.c.state == "running"),
    "renew_heads": _renew(heads, heads.c.instance), "owned_jobs": _owned_jobs, "head": _head,
    "take_head": _take_head, "release_head": _release_head, "program": _program, "programs": _programs,
    "program_versions": _program_versions, "insert_program": _insert(programs), "add_result": _add_result,
    "results": _results, "lock_job": _lock_job, "last_evaluation": _last_evaluation,
    "insert_evaluation": _insert(evaluations), "evaluations": _evaluations, "insert_upload": _insert(uploads), "upload": _by_id(uploads),
    "insert_key": _insert(api_keys), "key": _by_id(api_keys), "keys": _keys, "revoke_key": _revoke_key,
    "insert_audit": _insert_audit, "audit": _audit, "active_specs": _active_specs,
    "delete_job": _delete_where(jobs, "id"), "delete_results": _delete_where(results, "job_id"),
    "delete_idempotency": _delete_where(idempotency, "job_id"),
    "delete_evaluations": _delete_where(evaluations, "job_id"), "delete_upload": _delete_where(uploads, "id"),
    "old_jobs": _old_jobs, "old_uploads": _old_uploads,
}
"""Each statement's builder by name; the builder's arguments after the dialect are the statement's shape."""
