"""The job store on both backends (SQLite and a real PostgreSQL server): job lifecycle, idempotency, restart
semantics, leases and heads, results, saved evaluations, uploads, keys, migrations; and atomic file writes."""

from __future__ import annotations

import json
import os
import re
import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timezone

import pytest
import sqlalchemy as sa

from drivers.config import ConfigError, RetentionConfig, load_config
from service import retention
from service.auth import AuthError, authenticate, create_key, issue_key, list_keys, require_role, revoke_key
from service.evaluations import saved
from service.files import DataDir, atomic_path, safe_name, write_json
from service.store import (IdempotencyConflict, ResultRecord, Store, TooManyEvaluations, UploadRecord, schema,
                           sqlite_url)
from tests.postgres_support import postgres  # noqa: F401 (the session's server, a fixture)


@pytest.fixture(params=["sqlite", "postgresql"])
def open_store(request, tmp_path):
    """Opens a store on this test's database (the same one each call, as a restarted service would)."""
    url = None
    if request.param == "postgresql":
        server = request.getfixturevalue("postgres")
        url = server.database()
    opened = []

    def open_(**kwargs) -> Store:
        opened.append(Store(tmp_path, url, **kwargs))
        return opened[-1]
    open_.url = url or sqlite_url(tmp_path)
    yield open_
    for s in opened:
        s.close()
    if url is not None:
        server.drop(url)


@pytest.fixture()
def store(open_store):
    return open_store()


def test_the_default_store_is_the_data_directorys_sqlite_file_in_wal_mode(tmp_path):
    Store(tmp_path).close()
    mode = sqlite3.connect(tmp_path / "omm3d.sqlite").execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal"


def test_a_database_of_the_first_schema_is_migrated_and_keeps_its_jobs(tmp_path):
    # The jobs table as the first release wrote it: no eta_s column.
    db = sqlite3.connect(tmp_path / "omm3d.sqlite")
    db.executescript("""CREATE TABLE jobs (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT UNIQUE NOT NULL,
        kind TEXT NOT NULL, state TEXT NOT NULL, spec TEXT NOT NULL, created_at REAL NOT NULL, started_at REAL,
        finished_at REAL, phase TEXT NOT NULL DEFAULT 'queued', done INTEGER NOT NULL DEFAULT 0,
        total INTEGER NOT NULL DEFAULT 0, fraction REAL NOT NULL DEFAULT 0, error TEXT,
        warnings TEXT NOT NULL DEFAULT '[]');
        INSERT INTO jobs (id, kind, state, spec, created_at, phase, done, total, fraction)
        VALUES ('j_0123456789ab', 'zsweep', 'succeeded', '{"kind": "zsweep"}', 1.0, 'done', 3, 3, 1.0);""")
    db.close()
    store = Store(tmp_path)
    old = store.job("j_0123456789ab")
    assert old.state == "succeeded" and old.progress == {"phase": "done", "done": 3, "total": 3, "fraction": 1.0,
                                                         "eta_s": None}
    store.set_progress(old.id, "processing", 3, 3, 0.95, eta_s=12.5)
    assert store.job(old.id).eta_s == 12.5
    # The data steps of versions 2 and 3: a Z-sweep ran on the hardware lane, of the one head there was.
    assert (old.lane, old.head, old.owner) == ("hardware", schema.DEFAULT_HEAD, None)
    indexes = {row[0] for row in sqlite3.connect(tmp_path / "omm3d.sqlite").execute(
        "SELECT name FROM sqlite_master WHERE type = 'index' AND tbl_name = 'jobs'")}
    assert {"jobs_state", "jobs_lane", "jobs_finished"} <= indexes
    store.close()


def test_jobs_are_claimed_oldest_first_by_kind(store):
    a, _ = store.create_job("zsweep", {"kind": "zsweep", "n": 1})
    b, _ = store.create_job("process", {"kind": "process"})
    c, _ = store.create_job("zsweep", {"kind": "zsweep", "n": 2})
    claimed = store.claim_next({"zsweep"})
    assert claimed.id == a.id and claimed.state == "running" and claimed.started_at is not None
    assert store.claim_next({"zsweep"}).id == c.id
    assert store.claim_next({"zsweep"}) is None
    assert store.claim_next({"process", "reprocess"}).id == b.id


def test_finish_keeps_the_first_outcome(store):
    job, _ = store.create_job("zsweep", {})
    store.claim_next({"zsweep"})
    assert store.finish(job.id, "failed", "stage: no answer").state == "failed"
    again = store.finish(job.id, "succeeded")
    assert again.state == "failed" and again.error == "stage: no answer"


def test_cancel_only_from_queued_leaves_a_running_job_alone(store):
    job, _ = store.create_job("zsweep", {})
    store.claim_next({"zsweep"})
    assert store.finish(job.id, "cancelled", from_states=("queued",)).state == "running"


def test_idempotency_returns_the_first_job_and_refuses_a_different_body(store):
    first, created = store.create_job("zsweep", {"a": 1}, idempotency=("key1", "retry-7", "hash-a"))
    again, created_again = store.create_job("zsweep", {"a": 1}, idempotency=("key1", "retry-7", "hash-a"))
    assert created and not created_again and again.id == first.id
    other_caller, created_other = store.create_job("zsweep", {"a": 1}, idempotency=("key2", "retry-7", "hash-a"))
    assert created_other and other_caller.id != first.id
    with pytest.raises(IdempotencyConflict, match=f"retry-7.*{first.id}"):
        store.create_job("zsweep", {"a": 2}, idempotency=("key1", "retry-7", "hash-b"))
    assert store.list_jobs()[1] == 2


def test_restart_interrupts_running_jobs_and_keeps_queued_ones(open_store):
    first = open_store()
    running, _ = first.create_job("zsweep", {})
    queued, _ = first.create_job("zsweep", {})
    first.claim_next({"zsweep"})
    first.set_progress(running.id, "acquiring", 3, 10, 0.27)
    first.close()
    second = open_store()
    assert second.interrupt_running() == [running.id]
    record = second.job(running.id)
    assert record.state == "interrupted" and "raw data" in record.error and record.done == 3
    assert second.job(queued.id).state == "queued"


def test_hardware_jobs_are_claimed_for_their_head_only(open_store):
    cell_1, cell_2 = open_store(head="cell-1", instance="a"), open_store(head="cell-2", instance="b")
    first, _ = cell_1.create_job("zsweep", {}, lane="hardware")
    second, _ = cell_2.create_job("zsweep", {}, lane="hardware")
    offline, _ = cell_2.create_job("process", {}, lane="offline")
    claimed = cell_2.claim_next(lane="hardware", head="cell-2")  # its head's oldest, not the oldest of the lane
    assert (claimed.id, claimed.head, claimed.owner) == (second.id, "cell-2", "b")
    assert cell_2.claim_next(lane="hardware", head="cell-2") is None
    assert cell_1.claim_next(lane="offline").id == offline.id  # offline jobs: any instance, whatever the head
    assert (cell_1.job(offline.id).head, cell_1.job(offline.id).owner) == ("cell-2", "a")
    assert cell_1.claim_next(lane="hardware", head="cell-1").id == first.id


def test_a_restart_interrupts_only_this_instances_jobs(open_store):
    a, b = open_store(instance="a"), open_store(instance="b")
    mine, _ = b.create_job("zsweep", {})
    theirs, _ = a.create_job("zsweep", {})
    b.claim_next({"zsweep"})
    a.claim_next({"zsweep"})
    b.close()
    assert open_store(instance="b").interrupt_running() == [mine.id]
    assert a.job(theirs.id).state == "running"  # its lease (30 s) holds: instance a is alive


def test_an_expired_lease_interrupts_the_job_a_renewed_one_does_not(open_store):
    a, b = open_store(instance="a"), open_store(instance="b")
    kept, _ = a.create_job("zsweep", {})
    lost, _ = a.create_job("zsweep", {})
    a.claim_next({"zsweep"}, lease_s=0.5)
    b.claim_next({"zsweep"}, lease_s=0.5)
    for _ in range(8):  # a renews its job's lease for 0.8 s, b does not (it "crashed")
        assert a.heartbeat(lease_s=0.5) == ({kept.id}, set())
        time.sleep(0.1)
    assert a.interrupt_expired() == [lost.id]
    assert a.job(kept.id).state == "running"
    record = b.job(lost.id)
    assert record.state == "interrupted" and record.finished_at is not None
    assert record.error == "the service instance b running the job stopped renewing its lease; raw data gathered " \
                           "so far is kept"
    assert b.heartbeat() == (set(), set())  # b, back, finds it no longer holds the job


def test_a_cancel_request_reaches_the_running_instance_through_its_heartbeat(open_store):
    a, b = open_store(instance="a"), open_store(instance="b")
    job, _ = a.create_job("zsweep", {})
    a.claim_next({"zsweep"})
    assert b.request_cancel(job.id).state == "running"
    assert a.heartbeat() == ({job.id}, {job.id})
    queued, _ = a.create_job("zsweep", {})
    assert b.request_cancel(queued.id).state == "queued"  # only a running job is asked; a queued one is cancelled


def test_remote_jobs_are_the_other_instances_running_and_just_finished_ones(open_store):
    a, b = open_store(instance="a"), open_store(instance="b")
    ids = [a.create_job("zsweep", {})[0].id for _ in range(4)]
    for store in (a, b, b, b):
        store.claim_next({"zsweep"})
    a.finish(ids[0], "succeeded")
    b.finish(ids[1], "failed", "stage: no answer")
    since = time.time()
    b.finish(ids[2], "succeeded")
    assert {j.id for j in a.remote_jobs(since - 1)} == {ids[1], ids[2], ids[3]}
    assert {j.id for j in a.remote_jobs(since)} == {ids[2], ids[3]}  # ids[1] finished before the window
    assert b.remote_jobs(since) == []  # a's one job finished before it


def test_one_instance_owns_a_head(open_store):
    a, b = open_store(instance="a"), open_store(instance="b")
    assert a.claim_head("cell-1") is None and a.claim_head("cell-1") is None  # again, as after a restart
    assert b.claim_head("cell-1") == "a"
    a.release_head("cell-1")
    assert b.claim_head("cell-1") is None and a.claim_head("cell-1") == "b"
    assert a.claim_head("cell-2", lease_s=0.2) is None
    time.sleep(0.4)  # a crashed: its lease on cell-2 ran out
    assert b.claim_head("cell-2") is None


def test_concurrent_instances_share_idempotency_keys_and_program_versions(open_store):
    stores = [open_store(instance=f"i{n}") for n in range(4)]

    def submit(n: int):
        store = stores[n % 4]
        job, created = store.create_job("zsweep", {"n": 1}, idempotency=("key1", f"retry-{n // 4}", "hash"))
        program, new = store.add_program_version("flatness", "sha-1", {"steps": []}, f"file:{n}")
        return job.id, created, program.version, new
    with ThreadPoolExecutor(8) as pool:
        outcomes = list(pool.map(submit, range(40)))
    assert all(len({job_id for job_id, *_ in outcomes[n:n + 4]}) == 1 for n in range(0, 40, 4))
    assert sum(created for _, created, *_ in outcomes) == 10
    assert stores[0].list_jobs()[1] == 10
    assert {o[2] for o in outcomes} == {1} and sum(o[3] for o in outcomes) == 1


def test_results_uploads_and_keys_round_trip(store):
    first = ResultRecord("j_0123456789ab", "depth.tiff", "image/tiff", 10, "aa", "heights")
    store.add_result(first)
    store.add_result(ResultRecord("j_0123456789ab", "depth.tiff", "image/tiff", 12, "bb", "heights, again"))
    store.add_result(ResultRecord("j_0123456789ab", "all_in_focus.png", "image/png", 3, "cc"))
    assert [(r.name, r.size_bytes, r.sha256) for r in store.results(first.job_id)] == [
        ("all_in_focus.png", 3, "cc"), ("depth.tiff", 12, "bb")]  # written again: the record replaced
    upload = UploadRecord("u_0123456789ab", "stack.tiff", "tiff", 5 << 30, "dd", [11, 120, 160], "uint8", 2.5)
    store.add_upload(upload)
    assert store.upload(upload.id) == upload and store.upload("u_000000000000") is None
    key, record = issue_key(store, "viewer", "dashboard")
    assert store.keys() == [record] and authenticate(store, key) == record
    assert store.revoke_key(record.id) and not store.revoke_key(record.id)


def _evaluation(n: int) -> dict:
    """A saved evaluation's record as the API keeps it (the store does not look inside)."""
    return {"note": f"try {n}", "evaluation": [{"id": "step", "kind": "step_height"}], "tolerances": {},
            "characteristics": [{"name": "step.height", "value": 30.0 + n}], "verdict": None,
            "height_map": {"shape": [120, 160], "px_um": 0.69}}


def test_evaluations_are_numbered_per_job_and_go_with_its_record(store, tmp_path):
    a, b = (store.create_job("zsweep", {})[0] for _ in range(2))
    for job in (a, b):
        store.claim_next({"zsweep"})
        store.finish(job.id, "succeeded")
    numbers = [store.add_evaluation(job.id, _evaluation(n), "k1 (dashboard)", most=3).number
               for n, job in enumerate((a, a, b, a))]
    assert numbers == [1, 2, 1, 3]
    assert [(e.number, e.record) for e in store.evaluations(a.id)] == [(1, _evaluation(0)), (2, _evaluation(1)),
                                                                       (3, _evaluation(3))]
    second = store.evaluation(a.id, 2)
    assert (second.job_id, second.created_by, second.record) == (a.id, "k1 (dashboard)", _evaluation(1))
    assert store.evaluation(a.id, 4) is None and store.evaluation(b.id, 2) is None
    with pytest.raises(TooManyEvaluations, match=f"^job {a.id} already keeps 3 evaluations$"):
        store.add_evaluation(a.id, _evaluation(4), "k1 (dashboard)", most=3)
    assert store.add_evaluation("j_000000000000", _evaluation(0), "k1 (dashboard)", most=3) is None
    assert [e.number for e in store.evaluations(a.id)] == [1, 2, 3]  # the refused ones left nothing
    store.delete_job(a.id, "k1")  # DELETE /jobs/{id}
    assert store.evaluations(a.id) == [] and [e.number for e in store.evaluations(b.id)] == [1]
    report = retention.apply(store, DataDir(tmp_path), RetentionConfig(keep_days=1),
                             now=time.time() + 2 * retention.DAY_S)
    assert report.jobs == [b.id] and store.evaluations(b.id) == []


def test_saves_through_two_stores_at_once_take_different_numbers(open_store):
    # Two instances on one database (PostgreSQL: each its own connection pool) saving evaluations of one job at
    # the same moment: without the job's row locked both would read the same last number.
    stores = [open_store(instance="a"), open_store(instance="b")]
    job, _ = stores[0].create_job("zsweep", {})
    start = threading.Barrier(2)

    def save(n: int) -> int:
        start.wait(timeout=30)
        return stores[n % 2].add_evaluation(job.id, _evaluation(n), f"k{n % 2}", most=9999).number
    with ThreadPoolExecutor(2) as pool:
        assert sorted(pool.map(save, range(2))) == [1, 2]
        # Then 20 more, ten through each, two at a time.
        assert sorted(pool.map(save, range(2, 22))) == list(range(3, 23))
    listed = stores[1].evaluations(job.id)
    assert [e.number for e in listed] == list(range(1, 23)) and len({e.record["note"] for e in listed}) == 22


def _files_of_schema_5(data_dir, job_id: str, numbers: list[int], label: str = "old") -> list[dict]:
    """Evaluations as the releases before schema version 6 kept them: ``jobs/ID/evaluations/0001.json`` ... with
    the record's id, job, who and when (ISO, UTC) in the file (service.evaluations.save of those releases)."""
    records = []
    for n in numbers:
        records.append({"id": n, **_evaluation(n), "job": job_id, "created_by": f"k{n} ({label})",
                        "created_at": datetime(2026, 11, n, 8, 30, 15, 123456, tzinfo=timezone.utc).isoformat()})
        write_json(DataDir(data_dir).job(job_id) / "evaluations" / f"{n:04d}.json", records[-1])
    return records


def test_an_upgrade_moves_each_data_directorys_evaluation_files_into_the_store(open_store, tmp_path):
    first = open_store()
    job, _ = first.create_job("zsweep", {})
    first.close()
    engine = sa.create_engine(open_store.url.replace("postgresql://", "postgresql+psycopg://"))
    with engine.begin() as conn:  # back to version 5 as it was: no evaluations table
        conn.execute(sa.text("DROP TABLE evaluations"))
        conn.execute(schema.schema_version.update().values(version=5))
    old = _files_of_schema_5(tmp_path, job.id, [1, 2])
    _files_of_schema_5(tmp_path, "j_0000000000ff", [1])  # a deleted job's directory, not yet swept
    upgraded = open_store()
    with engine.connect() as conn:
        assert conn.execute(sa.select(schema.schema_version.c.version)).scalar_one() == schema.SCHEMA_VERSION
    engine.dispose()
    assert saved(upgraded, job.id) == [{**r, "created_at": datetime.fromisoformat(r["created_at"])} for r in old]
    assert not (tmp_path / "jobs" / job.id / "evaluations").exists()
    assert (tmp_path / "jobs" / "j_0000000000ff" / "evaluations" / "0001.json").is_file()

    # Another instance's data directory on the same (already migrated) database moves its own files at its first
    # start: its evaluation 1 of the job, taken by the first directory's, becomes the job's next number.
    theirs = _files_of_schema_5(tmp_path / "b", job.id, [1], "b")
    assert upgraded.add_evaluation(job.id, _evaluation(3), "k3 (new)", most=9999).number == 3
    Store(tmp_path / "b", open_store.url, instance="b").close()
    assert [(e["id"], e["created_by"]) for e in saved(upgraded, job.id)] == [
        (1, "k1 (old)"), (2, "k2 (old)"), (3, "k3 (new)"), (4, "k1 (b)")]
    # A start cut off between its commit and deleting the files finds them again: they are not moved twice.
    _files_of_schema_5(tmp_path / "b", job.id, [1], "b")
    Store(tmp_path / "b", open_store.url, instance="b").close()
    assert saved(upgraded, job.id)[3:] == [{**theirs[0], "id": 4, "created_at": datetime.fromisoformat(
        theirs[0]["created_at"])}]
    assert not (tmp_path / "b" / "jobs" / job.id / "evaluations").exists()


def test_the_schema_version_is_recorded_and_a_newer_database_is_refused(open_store):
    open_store().close()
    engine = sa.create_engine(open_store.url.replace("postgresql://", "postgresql+psycopg://"))
    with engine.begin() as conn:
        assert conn.execute(sa.select(schema.schema_version.c.version)).scalars().all() == [schema.SCHEMA_VERSION]
        conn.execute(schema.schema_version.update().values(version=schema.SCHEMA_VERSION + 1))
    engine.dispose()
    with pytest.raises(schema.SchemaTooNew, match=f"jobstore.url: the database has schema version "
                                                  f"{schema.SCHEMA_VERSION + 1}, newer than this omm3d's"):
        open_store()


def test_listing_filters_and_pages_newest_first(store):
    ids = [store.create_job("zsweep", {})[0].id for _ in range(5)]
    store.claim_next({"zsweep"})
    page, total = store.list_jobs(["queued"], limit=2, offset=1)
    assert total == 4 and [j.id for j in page] == [ids[3], ids[2]]


def test_keys_hashed_roles_and_revocation(tmp_path):
    key, record = create_key(tmp_path, "operator", "cell 3 PLC")
    raw = (tmp_path / "omm3d.sqlite").read_bytes()
    # The key is omm3d_<id>_<secret>; the secret is URL-safe base64 and may itself hold '_' (one key in ~64 starts
    # with it, which made a plain split("_")[2] empty and this test fail at random): split twice only.
    secret = key.split("_", 2)[2]
    assert len(secret) >= 32 and key.encode() not in raw and secret.encode() not in raw
    store = Store(tmp_path)
    assert authenticate(store, key).role == "operator"
    require_role(authenticate(store, key), "viewer")
    with pytest.raises(AuthError, match="needs the admin role; key .* is operator") as info:
        require_role(authenticate(store, key), "admin")
    assert info.value.forbidden
    with pytest.raises(AuthError, match="unknown API key"):
        authenticate(store, key[:-2] + "xx")
    with pytest.raises(AuthError, match="API key is required"):
        authenticate(store, None)
    with pytest.raises(ValueError, match="role: must be one of viewer, operator, admin, got 'root'"):
        issue_key(store, "root")
    store.close()
    revoke_key(tmp_path, record.id)
    with pytest.raises(ValueError, match=f"key_id: no active key '{record.id}'"):
        revoke_key(tmp_path, record.id)
    assert [k.revoked_at is not None for k in list_keys(tmp_path)] == [True]
    store = Store(tmp_path)
    with pytest.raises(AuthError, match="revoked"):
        authenticate(store, key)
    store.close()


def test_a_database_of_schema_4_gets_the_audit_trail_and_keeps_its_rows(tmp_path):
    # Version 4 as it was: no audit table, no jobs.submitted_by, no api_keys.expires_at.
    Store(tmp_path).close()
    with sqlite3.connect(tmp_path / "omm3d.sqlite") as db:
        db.executescript("""DROP TABLE audit; ALTER TABLE jobs DROP COLUMN submitted_by;
            ALTER TABLE api_keys DROP COLUMN expires_at; UPDATE schema_version SET version = 4;
            INSERT INTO jobs (id, kind, state, spec, created_at)
                VALUES ('j_0123456789ab', 'zsweep', 'queued', '{}', 1.0);
            INSERT INTO api_keys (id, hash, role, label, created_at) VALUES ('0badc0de', 'h', 'viewer', 'old', 2.0);""")
    store = Store(tmp_path)
    assert store.job("j_0123456789ab").submitted_by is None and store.key("0badc0de").expires_at is None
    assert store.audit_trail() == ([], 0)
    assert store.revoke_key("0badc0de", "cli")
    [line], _ = store.audit_trail()
    assert (line.actor, line.action, line.target) == ("cli", "key.revoked", "0badc0de")
    store.close()


def test_every_change_the_store_audits_is_written_with_its_line_or_not_at_all(store, monkeypatch):
    issue_key(store, "admin", "service PC")
    [admin] = store.keys()
    job, _ = store.create_job("zsweep", {"kind": "zsweep"}, actor=admin.id)
    store.add_program_version("flatness", "ab" * 32, {"steps": []}, f"api:{admin.id}")
    store.add_program_version("flatness", "cd" * 32, {"steps": [1]}, "file:programs/flatness.toml")
    store.finish(job.id, "succeeded")
    assert store.delete_job(job.id, admin.id).id == job.id
    lines, total = store.audit_trail()
    assert total == 5 and [(r.actor, r.actor_label, r.action, r.target) for r in lines[::-1]] == [
        ("system", "", "key.created", admin.id), (admin.id, "service PC", "job.submitted", job.id),
        (admin.id, "service PC", "program.created", "flatness/1"), ("file", "", "program.changed", "flatness/2"),
        (admin.id, "service PC", "job.deleted", job.id)]
    assert lines[1].detail == f"sha256 {'cd' * 6} from programs/flatness.toml"
    assert store.job(job.id) is None

    # An audit line that cannot be written takes its change back with it.
    def broken(*args, **kwargs):
        raise RuntimeError("disk full")
    monkeypatch.setattr("service.store._Db.audit", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        store.create_job("zsweep", {"kind": "zsweep"}, actor=admin.id)
    with pytest.raises(RuntimeError, match="disk full"):
        store.revoke_key(admin.id, admin.id)
    assert store.list_jobs()[1] == 0 and store.key(admin.id).revoked_at is None
    assert store.audit_trail()[1] == 5


def test_audit_lines_filter_by_time_actor_and_action_newest_first(store):
    for actor, action in (("a", "x"), ("b", "x"), ("a", "y"), ("a", "x")):
        store.record(actor, action, "t")
    middle = store.audit_trail()[0][1].at  # the third line's time
    page, total = store.audit_trail(actor="a", action="x", limit=1)
    assert total == 2 and [r.seq for r in page] == [4]
    assert [r.seq for r in store.audit_trail(actor="a", action="x", limit=1, offset=1)[0]] == [1]
    assert [r.seq for r in store.audit_trail(since=middle)[0]] == [4, 3]


def test_a_key_past_its_expiry_is_refused_naming_when(store, monkeypatch):
    key, record = issue_key(store, "viewer", "visitor", expires_in_days=2)
    assert record.expires_at == record.created_at + 2 * 86400
    assert authenticate(store, key) == record
    monkeypatch.setattr("service.auth.time.time", lambda: record.expires_at)
    with pytest.raises(AuthError, match=rf"^API key {record.id} expired at \d{{4}}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00$"):
        authenticate(store, key)
    for days in (0, -1, 3651):
        with pytest.raises(ValueError, match=rf"^expires_in_days: must be more than 0 and at most 3650, got {days}$"):
            issue_key(store, "viewer", expires_in_days=days)


def test_atomic_path_leaves_nothing_under_the_final_name_on_failure(tmp_path):
    target = tmp_path / "depth.tiff"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            assert tmp.suffix == ".tiff" and tmp.parent == tmp_path
            tmp.write_bytes(b"half a file")
            raise RuntimeError("crash while writing")
    assert not target.exists() and os.listdir(tmp_path) == []
    with atomic_path(target) as tmp:
        tmp.write_bytes(b"complete")
    assert target.read_bytes() == b"complete" and os.listdir(tmp_path) == ["depth.tiff"]


@pytest.mark.parametrize("name", ["../job.json", "a/b", ".hidden", "", "x" * 200, "..", "a\\b"])
def test_result_names_cannot_escape_the_job_directory(tmp_path, name):
    with pytest.raises(ValueError, match="result: .* is not a plain file name"):
        DataDir(tmp_path).result("j_0123456789ab", name)
    assert safe_name("depth.tiff") == "depth.tiff"


@pytest.mark.parametrize(("url", "message"), [
    ("mysql://db/omm3d", "jobstore.url: 'mysql://db/omm3d' is neither sqlite:///FILE nor postgresql://..."),
    ("postgresql://omm3d:secret@db/omm3d", "jobstore.url: no password in the URL"),
])
def test_jobstore_configuration_refuses_other_databases_and_passwords(tmp_path, url, message):
    config = tmp_path / "head.toml"
    config.write_text(f'[jobstore]\nurl = "{url}"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_config(config)


def test_a_configured_store_is_the_configurations(tmp_path):
    config = tmp_path / "head.toml"
    config.write_text(f'[jobstore]\nurl = "sqlite:///{tmp_path}/queue.sqlite"\nhead = "cell-3"\ninstance = "pc-3"\n',
                      encoding="utf-8")
    store = Store.configured(tmp_path / "data", load_config(config).jobstore)
    job, _ = store.create_job("zsweep", {}, lane="hardware")
    assert (store.backend, store.head, store.instance, job.head) == ("sqlite", "cell-3", "pc-3", "cell-3")
    store.close()
    assert (tmp_path / "queue.sqlite").exists() and not (tmp_path / "data" / "omm3d.sqlite").exists()


def test_an_unreachable_database_is_a_clear_error(tmp_path):
    # A socket directory with no server in it: libpq's own reason, named after the setting.
    with pytest.raises(ValueError, match=r"jobstore.url: cannot connect to the database: .*No such file"):
        Store(tmp_path, f"postgresql://omm3d@/omm3d?host={tmp_path}")
