"""Retention and deletion (service.retention) on both job-store backends: exactly what finished before the limit
goes, record first and files after, what a queued job reads stays, a deletion cut off between its commit and its
files is swept at the next start; and a real server applying ``[retention]`` at start."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
import time

import pytest

from drivers.config import ConfigError, RetentionConfig, load_config
from service import retention
from service.files import DataDir
from service.store import SYSTEM, StillActive, Store, UploadRecord
from tests.test_api_support import ServerProcess, wait_for, write_config
from tests.postgres_support import postgres  # noqa: F401 (the session's server, a fixture)
from tests.test_store import open_store, store  # noqa: F401 (the two-backend fixtures)

KEEP_DAYS = 90.0


def _finished_job(store, data: DataDir, *, raw_bytes: int = 3000, result_bytes: int = 500, spec: dict | None = None
                  ) -> tuple[str, int]:
    """A succeeded job with files under raw/ and results/; returns its id and the bytes written."""
    job, _ = store.create_job("zsweep", spec or {"kind": "zsweep"}, actor="k1")
    for folder, size in ((data.raw(job.id), raw_bytes), (data.results(job.id), result_bytes)):
        folder.mkdir(parents=True)
        (folder / "data.bin").write_bytes(b"\0" * size)
    store.finish(job.id, "succeeded")
    time.sleep(0.02)  # successive finish times apart by far more than a float's resolution at 90 days (2e-7 s)
    return job.id, raw_bytes + result_bytes


def _backdate(data_dir, job_id: str, days: float) -> None:
    with sqlite3.connect(data_dir / "omm3d.sqlite") as db:
        db.execute("UPDATE jobs SET finished_at = finished_at - ? WHERE id = ?", (days * retention.DAY_S, job_id))


def _upload(store, data: DataDir, created_at: float, size: int = 700) -> str:
    upload_id = f"u_{int(created_at * 1000) % 10**12:012d}"
    data.upload(upload_id).mkdir(parents=True)
    (data.upload_stack(upload_id, "npy")).write_bytes(b"\0" * size)
    store.add_upload(UploadRecord(id=upload_id, filename="stack.npy", format="npy", size_bytes=size, sha256="0" * 64,
                                  shape=[3, 4, 5], dtype="uint8", created_at=created_at))
    return upload_id


def test_retention_deletes_exactly_what_is_older_than_the_limit(store, tmp_path):
    data = DataDir(tmp_path)
    old_upload = _upload(store, data, time.time() - 1.0)
    old_job, old_bytes = _finished_job(store, data)
    read_job, _ = _finished_job(store, data)
    cutoff = time.time()
    time.sleep(0.02)
    new_job, _ = _finished_job(store, data)
    new_upload = _upload(store, data, time.time())
    reader, _ = store.create_job("reprocess", {"kind": "reprocess", "job": read_job})  # queued: it needs read_job
    policy = RetentionConfig(keep_days=KEEP_DAYS)
    now = cutoff + KEEP_DAYS * retention.DAY_S

    preview = retention.apply(store, data, policy, now=now, dry_run=True)
    assert (preview.jobs, preview.uploads, preview.skipped) == ([old_job], [old_upload], [read_job])
    assert preview.freed_bytes == old_bytes + 700
    assert store.job(old_job) is not None and data.job(old_job).is_dir()
    assert store.audit_trail(action="job.deleted")[1] == 0

    done = retention.apply(store, data, policy, now=now)
    assert (done.jobs, done.uploads, done.skipped, done.freed_bytes) == (
        preview.jobs, preview.uploads, preview.skipped, preview.freed_bytes)
    assert store.job(old_job) is None and not data.job(old_job).exists()
    assert store.upload(old_upload) is None and not data.upload(old_upload).exists()
    for kept in (read_job, new_job, reader.id):
        assert store.job(kept) is not None
    assert data.job(read_job).is_dir() and store.upload(new_upload) is not None
    lines, _ = store.audit_trail(actor=SYSTEM)
    assert [(line.action, line.target) for line in lines] == [
        ("retention.run", None), ("upload.deleted", old_upload), ("job.deleted", old_job)]
    assert lines[0].detail == f"1 jobs, 1 uploads, raw data of 0 jobs; {old_bytes + 700} bytes"
    assert lines[2].detail == "retention: older than 90 days"


def test_keep_raw_days_deletes_the_raw_frames_and_keeps_the_record_and_results(store, tmp_path):
    data = DataDir(tmp_path)
    job_id, _ = _finished_job(store, data, raw_bytes=4096)
    report = retention.apply(store, data, RetentionConfig(keep_raw_days=7), now=time.time() + 7 * retention.DAY_S)
    assert (report.raw, report.jobs, report.freed_bytes) == ([job_id], [], 4096)
    assert not data.raw(job_id).exists() and (data.results(job_id) / "data.bin").is_file()
    assert store.job(job_id).state == "succeeded"
    # A second run finds nothing left to delete and writes no line.
    again = retention.apply(store, data, RetentionConfig(keep_raw_days=7), now=time.time() + 7 * retention.DAY_S)
    assert again.raw == [] and store.audit_trail(action="retention.run")[1] == 1


def test_retention_is_off_by_default(store, tmp_path):
    data = DataDir(tmp_path)
    job_id, _ = _finished_job(store, data)
    report = retention.apply(store, data, load_config(None).retention, now=time.time() + 10**6 * retention.DAY_S)
    assert (report.jobs, report.uploads, report.raw, report.freed_bytes) == ([], [], [], 0)
    assert store.job(job_id) is not None and store.audit_trail(action="retention.run")[1] == 0


def test_only_this_instances_jobs_are_retained_by_it(open_store, tmp_path):  # noqa: F811
    here, other = open_store(instance="here"), open_store(instance="other")
    for s in (here, other):
        job, _ = s.create_job("zsweep", {"kind": "zsweep"}, head=s.instance)
        assert s.claim_next(lane=None, kinds=["zsweep"], head=s.instance).id == job.id
        s.finish(job.id, "succeeded")
    cancelled, _ = here.create_job("zsweep", {"kind": "zsweep"})
    here.finish(cancelled.id, "cancelled")  # never claimed: no instance's
    later = time.time() + 1
    mine = here.finished_before(later)
    assert len(mine) == 2 and cancelled.id in mine
    assert set(mine) | set(other.finished_before(later)) == {j.id for j in here.list_jobs(limit=10)[0]}


def test_a_job_or_upload_a_queued_job_reads_is_not_deleted(store, tmp_path):
    data = DataDir(tmp_path)
    upload_id = _upload(store, data, time.time())
    job, _ = store.create_job("process", {"kind": "process", "upload": upload_id})
    with pytest.raises(StillActive, match=f"^upload {upload_id} is read by job {job.id}, which has not finished$"):
        retention.delete_upload(store, data, upload_id, "k1")
    with pytest.raises(StillActive, match=f"^job {job.id} is queued; cancel it first$"):
        retention.delete_job(store, data, job.id, "k1")
    assert store.upload(upload_id) is not None and data.upload(upload_id).is_dir()
    assert store.audit_trail(action="upload.deleted")[1] == 0
    store.finish(job.id, "cancelled")
    assert retention.delete_upload(store, data, upload_id, "k1") == 700
    assert retention.delete_upload(store, data, upload_id, "k1") is None


def test_a_deletion_cut_off_before_its_files_is_swept_at_the_next_start(store, tmp_path):
    data = DataDir(tmp_path)
    deleted, _ = _finished_job(store, data)
    kept, _ = _finished_job(store, data)
    store.delete_job(deleted, "k1")  # the record's transaction committed; the process died before the files went
    upload_dir = data.upload("u_0123456789ab")  # an upload cut off before its record
    upload_dir.mkdir()
    (upload_dir / ".stack.part").write_bytes(b"II*\0")
    settled = time.time() - retention.ORPHAN_GRACE_S - 1
    for path in (data.job(deleted), data.job(kept), upload_dir):
        os.utime(path, (settled, settled))
    receiving = data.upload("u_ba9876543210")  # another instance's upload under way on shared storage
    receiving.mkdir()
    assert retention.sweep_orphans(store, data) == [str(data.job(deleted)), str(upload_dir)]
    assert not data.job(deleted).exists() and not upload_dir.exists()
    assert data.job(kept).is_dir() and receiving.is_dir()


def test_the_policy_is_checked_in_the_configuration(tmp_path):
    path = tmp_path / "head.toml"
    path.write_text("[retention]\nkeep_days = 0\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="retention.keep_days: Input should be greater than 0"):
        load_config(path)


def test_the_service_applies_its_policy_at_start(tmp_path):
    data_dir = tmp_path / "data"
    config = write_config(tmp_path / "head.toml")
    config.write_text(config.read_text() + "[retention]\nkeep_days = 30\n", encoding="utf-8")
    seeded = Store(data_dir)
    data = DataDir(data_dir)
    spec = {"kind": "zsweep", "z_um": [0.0, 10.0, 20.0]}  # the API shows it: a spec it accepts
    old, _ = _finished_job(seeded, data, spec=spec)
    recent, _ = _finished_job(seeded, data, spec=spec)
    seeded.close()
    _backdate(data_dir, old, 31)
    server = ServerProcess(data_dir, config).start()
    try:
        with server.http() as admin:
            # The record goes first, the files after it: wait for both.
            wait_for(lambda: admin.get(f"/api/v1/jobs/{old}").status_code == 404 and not data.job(old).exists(), 30,
                     "the start-up retention run")
            assert admin.get(f"/api/v1/jobs/{recent}").status_code == 200 and data.job(recent).is_dir()
            [line] = wait_for(lambda: admin.get("/api/v1/audit", params={"action": "retention.run"}).json()["items"],
                              10, "the run's audit line, written after its deletions")
            assert line["actor"] == "system" and line["detail"].startswith("1 jobs, 0 uploads")
            preview = admin.get("/api/v1/retention").json()
            assert preview == {"dry_run": True, "keep_days": 30.0, "keep_raw_days": None, "jobs": [], "uploads": [],
                               "raw": [], "skipped": [], "freed_bytes": 0}
    finally:
        server.stop()


def test_the_timer_applies_the_policy_again_at_each_interval(tmp_path):
    store = Store(tmp_path)
    data = DataDir(tmp_path)
    first, _ = _finished_job(store, data)
    _backdate(tmp_path, first, 2)
    timer = retention.RetentionTimer(store, data, RetentionConfig(keep_days=1), interval_s=0.05)
    timer.start()
    try:
        wait_for(lambda: store.job(first) is None, 10, "the run at start")
        second, _ = _finished_job(store, data)
        _backdate(tmp_path, second, 2)  # too old only after the first run
        # The record goes first, the files after it: wait for both.
        wait_for(lambda: store.job(second) is None and not data.job(second).exists(), 10, "a later run")
    finally:
        timer.stop()
        store.close()


def test_omm3d_retention_prints_what_it_would_delete_and_then_deletes_it(tmp_path):
    config = tmp_path / "head.toml"
    config.write_text("[retention]\nkeep_days = 30\n", encoding="utf-8")
    store = Store(tmp_path / "data")
    data = DataDir(tmp_path / "data")
    old, size = _finished_job(store, data)
    store.close()
    _backdate(tmp_path / "data", old, 31)
    command = [sys.executable, "-m", "service.cli", "retention", "--config", str(config), "--data-dir",
               str(tmp_path / "data")]
    dry = subprocess.run([*command, "--dry-run"], capture_output=True, text=True, timeout=120)
    assert dry.returncode == 0, dry.stderr
    assert dry.stdout.splitlines() == [f"would delete {old}",
                                       f"would delete 1 jobs, 0 uploads, raw data of 0 jobs: {size / 2**20:.1f} MiB"]
    assert data.job(old).is_dir()
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.splitlines()[0] == f"deleted {old}"
    assert not data.job(old).exists()
    store = Store(tmp_path / "data")
    try:
        lines = store.audit_trail(actor="cli")[0]
        assert [(line.action, line.target) for line in lines] == [("retention.run", None), ("job.deleted", old)]
    finally:
        store.close()
