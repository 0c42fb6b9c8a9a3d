"""A full data directory (issue 18 row 6) on a small file system the test makes: a 60 MiB tmpfs mounted as root.

Jobs and uploads are refused with 507 while less than the configured minimum is free (the software stop still
works), a job that fills the disk anyway fails saying "disk full", submissions work again once space is freed, and
the SQLite database comes out intact. Elsewhere than as root (where mounting is allowed) the test is skipped.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_api_support import REPO, ServerProcess, wait_for, write_config

MIN_FREE_BYTES = 4 << 20
MiB = 1 << 20


@pytest.fixture
def small_fs(tmp_path):
    mount_point = tmp_path / "fs"
    mount_point.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a 60 MiB tmpfs needs root (CI runs as root)")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=60m", "tmpfs", str(mount_point)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)


def _leave_free(ballast: Path, free_bytes: int) -> None:
    """Grow or shrink ``ballast`` until its file system has about ``free_bytes`` free."""
    current = ballast.stat().st_size if ballast.exists() else 0
    size = max(0, current + shutil.disk_usage(ballast.parent).free - free_bytes)
    with ballast.open("ab") as handle:
        handle.truncate(size)
        if size > current:
            os.posix_fallocate(handle.fileno(), current, size - current)


def _ended(client, job_id: str):
    return wait_for(lambda: (j := client.get(f"/api/v1/jobs/{job_id}").json())["state"] not in ("queued", "running")
                    and j, 180, f"job {job_id} to end")


def test_a_full_disk_refuses_jobs_with_507_fails_a_filling_job_clearly_and_recovers(small_fs, tmp_path):
    data = small_fs / "data"
    ballast = small_fs / "ballast"
    server = ServerProcess(data, write_config(tmp_path / "head.toml", "step", 30.0),
                           serve_kwargs={"min_free_bytes": MIN_FREE_BYTES}).start()
    try:
        with server.http() as http:
            _leave_free(ballast, 2 * MiB)
            job = http.post("/api/v1/jobs", json={"kind": "zsweep", "z_um": [0, 10, 20]})
            assert job.status_code == 507
            free_mib = float(job.json()["detail"].split(" MiB free")[0].rsplit(" ", 1)[1])
            assert 1.0 < free_mib < 3.0  # what _leave_free left, give or take the server's own writes
            assert job.json()["detail"] == (f"the data directory has {free_mib:.1f} MiB free; 4.0 MiB must remain free "
                                            "(omm3d serve --min-free-mb): delete old jobs or uploads, or enlarge the "
                                            "disk")
            # 1 MiB of file in a multipart body of 1 MiB and some 200 bytes: 1.0 MiB as the message rounds it.
            upload = http.post("/api/v1/uploads", files={"file": ("s.tif", b"II*\x00" + bytes(1 << 20))})
            assert upload.status_code == 507 and " MiB free; 1.0 MiB for the upload and 4.0 MiB must " \
                                                 "remain free" in upload.json()["detail"]
            # The direct commands never depend on disk space; reading neither.
            assert http.post("/api/v1/instrument/stop", json={"reason": "disk test"}).status_code == 200
            assert http.post("/api/v1/instrument/reset").status_code == 200
            assert http.get("/api/v1/jobs").json()["total"] == 0

            # Room for the check but not for the job: 601 raw slices of 160x120 pixels are 11 MB.
            _leave_free(ballast, MIN_FREE_BYTES + 2 * MiB)
            filling = http.post("/api/v1/jobs", json={"kind": "zsweep", "z_um": {"start": 0, "stop": 300,
                                                                                  "step": 0.5}})
            assert filling.status_code == 202, filling.text
            failed = _ended(http, filling.json()["id"])
            assert failed["state"] == "failed"
            assert failed["error"].startswith("disk full: [Errno 28] No space left on device"), failed["error"]
            assert failed["error"].endswith("free space in the data directory, then submit the job again")

            ballast.unlink()
            again = http.post("/api/v1/jobs", json={"kind": "zsweep", "z_um": {"start": -10, "stop": 40, "step": 5}})
            assert again.status_code == 202
            assert _ended(http, again.json()["id"])["state"] == "succeeded"
    finally:
        server.stop()
    with sqlite3.connect(data / "omm3d.sqlite") as db:
        assert db.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        states = dict(db.execute("SELECT state, COUNT(*) FROM jobs GROUP BY state").fetchall())
    assert states == {"failed": 1, "succeeded": 1}


def test_a_key_made_on_a_full_disk_fails_in_one_line(small_fs):
    # `omm3d keys create` works on the data directory's job store itself (no server): on a full disk SQLite cannot
    # open its journal, and the CLI says so in one line instead of SQLAlchemy's traceback.
    data = small_fs / "data"
    command = [sys.executable, "-m", "service.cli", "keys", "create", "--role", "viewer", "--data-dir", str(data)]
    assert subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=120).returncode == 0
    _leave_free(small_fs / "ballast", 0)
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1 and done.stdout == "", done
    [line] = done.stderr.splitlines()
    assert line.startswith("omm3d: the job store failed: ") and line.endswith(f"(the disk of {data} is full)"), line
