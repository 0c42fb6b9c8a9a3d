"""The audit trail, key expiry and the delete routes through a real server (tests/test_api_support.py): one line
per action with its actor, the admin-only routes, an expired key refused and counted by the throttle, a deleted
job's or upload's files gone; a server on PostgreSQL too. The store's side on both backends is in
tests/test_store.py and tests/test_retention.py."""

from __future__ import annotations

import io
import tomllib
from datetime import datetime, timedelta, timezone

import httpx
import numpy as np
import pytest

from service.limits import DEFAULT_MAX_AUTH_FAILURES
from tests.postgres_support import postgres  # noqa: F401 (the session's server, a fixture)
from tests.test_api_programs import STEP_TOML
from tests.test_api_support import ServerProcess, wait_for, write_config

QUICK_SWEEP = {"kind": "zsweep", "z_um": [0.0, 10.0, 20.0], "outputs": ["sff"]}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("audit")
    srv = ServerProcess(root / "data", write_config(root / "head.toml", "step", 30.0)).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def admin(server):
    with server.http() as client:
        yield client


def _key(admin: httpx.Client, role: str, label: str, **extra) -> dict:
    created = admin.post("/api/v1/keys", json={"role": role, "label": label, **extra})
    assert created.status_code == 201, created.text
    return created.json()


@pytest.fixture(scope="module")
def operator(server, admin):
    record = _key(admin, "operator", "line 3 PLC")
    with server.http(record["key"]) as client:
        client.key_id = record["id"]
        yield client


def _trail(admin: httpx.Client, **params) -> dict:
    page = admin.get("/api/v1/audit", params=params)
    assert page.status_code == 200, page.text
    return page.json()


def _finished(client: httpx.Client, job_id: str) -> dict:
    return wait_for(lambda: (job := client.get(f"/api/v1/jobs/{job_id}").json())["state"] not in
                    ("queued", "running") and job, 60, f"job {job_id} to finish")


def test_each_action_leaves_one_audit_line_naming_who_and_what(server, admin, operator):
    admin_id = admin.get("/api/v1/keys/me").json()["id"]
    start = _trail(admin)["items"][0]["seq"]  # the startup key's lines come before
    # A latched stop keeps a hardware job queued, so it can be cancelled before it starts.
    assert operator.post("/api/v1/instrument/stop", json={"reason": "door open"}).status_code == 200
    # The stop's line is written after its answer (it never waits for the database): in order once it is there.
    wait_for(lambda: _trail(admin, action="instrument.stopped")["total"] == 1, 10, "the stop's audit line")
    submitted = operator.post("/api/v1/jobs", json=QUICK_SWEEP)
    assert submitted.status_code == 202
    job = submitted.json()
    assert job["submitted_by"] == operator.key_id
    assert operator.post(f"/api/v1/jobs/{job['id']}/cancel").json()["state"] == "cancelled"
    assert operator.post("/api/v1/instrument/reset").status_code == 200
    assert operator.post("/api/v1/instrument/reconnect").status_code == 200
    definition = tomllib.loads(STEP_TOML)
    assert admin.put("/api/v1/programs/audited", json=definition).status_code == 201
    changed = {**definition, "description": "changed"}
    assert admin.put("/api/v1/programs/audited", json=changed).status_code == 201
    assert admin.put("/api/v1/programs/audited", json=changed).status_code == 200  # no new version, no line
    temporary = _key(admin, "viewer", "visitor", expires_in_days=1)
    assert admin.delete(f"/api/v1/keys/{temporary['id']}").status_code == 204
    assert admin.delete(f"/api/v1/jobs/{job['id']}").status_code == 204

    lines = [line for line in _trail(admin, limit=200)["items"] if line["seq"] > start][::-1]
    assert [(line["actor"], line["action"], line["target"]) for line in lines] == [
        (operator.key_id, "instrument.stopped", None),
        (operator.key_id, "job.submitted", job["id"]),
        (operator.key_id, "job.cancelled", job["id"]),
        (operator.key_id, "instrument.reset", None),
        (operator.key_id, "instrument.reconnected", None),
        (admin_id, "program.created", "audited/1"),
        (admin_id, "program.changed", "audited/2"),
        (admin_id, "key.created", temporary["id"]),
        (admin_id, "key.revoked", temporary["id"]),
        (admin_id, "job.deleted", job["id"]),
    ]
    assert {line["actor_label"] for line in lines[:5]} == {"line 3 PLC"}
    details = [line["detail"] for line in lines]
    assert details[0] == "door open" and details[1] == "zsweep" and details[2] == "cancelled before it started"
    assert details[4] == "every device connected" and details[9] == "zsweep, cancelled"
    assert details[7].startswith("viewer 'visitor', expires ")
    times = [datetime.fromisoformat(line["at"]) for line in lines]
    assert times == sorted(times) and all(t.tzinfo is not None and t.utcoffset() == timedelta(0) for t in times)


def test_the_trail_is_filtered_and_paginated_like_the_job_list(admin, operator):
    submitted = [operator.post("/api/v1/jobs", json=QUICK_SWEEP).json()["id"] for _ in range(3)]
    for job_id in submitted:
        _finished(operator, job_id)
    mine = _trail(admin, actor=operator.key_id, action="job.submitted", limit=2)
    assert mine["total"] >= 3 and [line["target"] for line in mine["items"]] == submitted[:0:-1]
    assert mine["next"] == f"/api/v1/audit?actor={operator.key_id}&action=job.submitted&limit=2&offset=2"
    rest = admin.get(mine["next"]).json()
    assert rest["items"][0]["target"] == submitted[0] and rest["offset"] == 2
    later = datetime.now(timezone.utc) + timedelta(hours=1)
    assert _trail(admin, since=later.isoformat())["total"] == 0
    assert admin.get("/api/v1/audit", params={"action": "job.submitted\u202e"}).status_code == 422


def test_the_trail_can_only_be_read_and_only_by_an_admin(server, admin, operator):
    viewer_record = _key(admin, "viewer", "wall display")
    with server.http(viewer_record["key"]) as viewer:
        for client, role in ((viewer, "viewer"), (operator, "operator")):
            key_id = client.get("/api/v1/keys/me").json()["id"]
            for method, path in (("GET", "/api/v1/audit"), ("DELETE", "/api/v1/jobs/j_000000000000"),
                                 ("DELETE", "/api/v1/uploads/u_000000000000"), ("GET", "/api/v1/retention"),
                                 ("POST", "/api/v1/retention")):
                refused = client.request(method, path)
                assert refused.status_code == 403, (method, path)
                assert refused.json()["detail"] == f"this needs the admin role; key {key_id} is {role}"
    for method in ("POST", "PUT", "PATCH", "DELETE"):
        assert admin.request(method, "/api/v1/audit").status_code == 405


def test_an_expired_key_is_refused_naming_when_and_counts_as_a_failed_authentication(server, admin):
    # 2e-5 days = 1.7 s, a short wait (that a key is accepted before its expiry: tests/test_store.py, where the
    # clock is set instead of raced against on a loaded machine).
    record = _key(admin, "viewer", "short-lived", expires_in_days=2e-5)
    expires_at = datetime.fromisoformat(record["expires_at"])
    created_at = datetime.fromisoformat(record["created_at"])
    # 1 ms: the two times are one float's epoch seconds apart, rounded to microseconds each.
    assert abs((expires_at - created_at).total_seconds() - 2e-5 * 86400) < 1e-3
    transport = httpx.HTTPTransport(local_address="127.0.0.7")  # a client address of its own, for the throttle
    with httpx.Client(base_url=server.url, timeout=30, headers={"X-API-Key": record["key"]},
                      transport=transport) as client:
        wait_for(lambda: datetime.now(timezone.utc) > expires_at, 10, "the key to expire")
        refused = client.get("/api/v1/jobs")
        assert refused.status_code == 401
        assert refused.json()["detail"] == (f"API key {record['id']} expired at "
                                            f"{expires_at.isoformat(timespec='seconds')}")
        for _ in range(DEFAULT_MAX_AUTH_FAILURES - 1):
            assert client.get("/api/v1/jobs").status_code == 401
        assert client.get("/api/v1/jobs").status_code == 429
    listed = {k["id"]: k for k in admin.get("/api/v1/keys").json()}
    assert listed[record["id"]]["expires_at"] == record["expires_at"]
    assert admin.post("/api/v1/keys", json={"role": "viewer", "expires_in_days": 0}).status_code == 422


def test_deleting_a_job_frees_its_files_and_a_queued_one_is_refused(server, admin, operator):
    job = _finished(operator, operator.post("/api/v1/jobs", json=QUICK_SWEEP).json()["id"])
    assert job["state"] == "succeeded"
    folder = server.data_dir / "jobs" / job["id"]
    assert (folder / "raw").is_dir() and any((folder / "results").iterdir())
    assert admin.delete(f"/api/v1/jobs/{job['id']}").status_code == 204
    assert not folder.exists()
    assert operator.get(f"/api/v1/jobs/{job['id']}").status_code == 404
    assert operator.get(f"/api/v1/jobs/{job['id']}/results").status_code == 404
    again = admin.delete(f"/api/v1/jobs/{job['id']}")
    assert again.status_code == 404 and again.json()["detail"] == f"job_id: no job {job['id']!r}"

    assert operator.post("/api/v1/instrument/stop").status_code == 200
    try:
        queued = operator.post("/api/v1/jobs", json=QUICK_SWEEP).json()
        refused = admin.delete(f"/api/v1/jobs/{queued['id']}")
        assert refused.status_code == 409
        assert refused.json()["detail"] == f"job_id: job {queued['id']} is queued; cancel it first"
        operator.post(f"/api/v1/jobs/{queued['id']}/cancel")
    finally:
        operator.post("/api/v1/instrument/reset")


def test_deleting_an_upload_frees_its_file(server, admin, operator):
    buffer = io.BytesIO()
    np.save(buffer, np.random.default_rng(5).integers(0, 255, (4, 24, 32), dtype=np.uint8))
    upload = operator.post("/api/v1/uploads", files={"file": ("stack.npy", buffer.getvalue())})
    assert upload.status_code == 201, upload.text
    upload_id = upload.json()["id"]
    folder = server.data_dir / "uploads" / upload_id
    assert (folder / "stack.npy").is_file()
    assert admin.delete(f"/api/v1/uploads/{upload_id}").status_code == 204
    assert not folder.exists()
    assert operator.get(f"/api/v1/uploads/{upload_id}").status_code == 404
    [line] = _trail(admin, action="upload.deleted", limit=1)["items"]
    assert (line["target"], line["detail"]) == (upload_id, "stack.npy")



def test_a_server_on_postgresql_keeps_the_same_trail_and_deletes_the_same_way(postgres, tmp_path):  # noqa: F811
    url = postgres.database()
    config = write_config(tmp_path / "head.toml", "step", 30.0)
    config.write_text(config.read_text() + f'[jobstore]\nurl = "{url}"\n', encoding="utf-8")
    srv = ServerProcess(tmp_path / "data", config).start()
    try:
        with srv.http() as admin:
            admin_id = admin.get("/api/v1/keys/me").json()["id"]
            job = _finished(admin, admin.post("/api/v1/jobs", json=QUICK_SWEEP).json()["id"])
            assert job["state"] == "succeeded" and job["submitted_by"] == admin_id
            assert (srv.data_dir / "jobs" / job["id"] / "raw").is_dir()
            assert admin.delete(f"/api/v1/jobs/{job['id']}").status_code == 204
            assert not (srv.data_dir / "jobs" / job["id"]).exists()
            lines = _trail(admin, actor=admin_id)["items"]
            assert [(line["action"], line["target"]) for line in lines] == [
                ("job.deleted", job["id"]), ("job.submitted", job["id"])]
            instance = admin.get("/api/v1/keys/me").json()["label"]
            assert instance.startswith("startup ") and {line["actor_label"] for line in lines} == {instance}
    finally:
        srv.stop()
        postgres.drop(url)
