"""Authentication before the body, the body caps and the failed-authentication throttle (issue 18, rows 3 and 9),
against a real server on loopback.

The bodies are sent over a raw socket, as an attacker would: the client keeps writing while a second thread reads
the answer, so the test sees the 401 arrive while most of the body is still unsent, and reads the server's peak
resident memory (``VmHWM`` of ``/proc/PID/status``) before and after.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import httpx
import pytest

from service.auth import create_key
from service.limits import DEFAULT_AUTH_WINDOW_S, DEFAULT_MAX_AUTH_FAILURES, DEFAULT_MAX_JSON_BYTES
from tests.test_api_support import ServerProcess, free_port, wait_for, write_config

MAX_UPLOAD_BYTES = 64 << 20
RSS_BOUND_BYTES = 100 << 20  # the brief's bound; the body is 4x that (JSON) or 0.6x the upload limit


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("security")
    spool = root / "tmp"
    spool.mkdir()
    before = os.environ.get("TMPDIR")
    os.environ["TMPDIR"] = str(spool)  # the server's multipart spool files would land here
    try:
        srv = ServerProcess(root / "data", write_config(root / "head.toml", "step", 30.0),
                            max_upload_bytes=MAX_UPLOAD_BYTES).start()
    finally:
        if before is None:
            del os.environ["TMPDIR"]
        else:
            os.environ["TMPDIR"] = before
    srv.spool = spool
    yield srv
    srv.stop()


def _peak_rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmHWM in /proc/PID/status")


def _send_body(port: int, path: str, total_bytes: int, content_type: str, key: str = "") -> tuple[int, bytes, int]:
    """POST ``total_bytes`` of body to ``path`` over a raw socket; returns the status, the answer's body and how
    many body bytes had been written when the answer arrived."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=20)
    head = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {content_type}\r\n"
            f"Content-Length: {total_bytes}\r\n" + (f"X-API-Key: {key}\r\n" if key else "") + "\r\n")
    sock.sendall(head.encode())
    sent, answered_at, answer = 0, [None], bytearray()

    def read() -> None:
        try:
            while chunk := sock.recv(65536):
                if answered_at[0] is None:
                    answered_at[0] = sent
                answer.extend(chunk)
        except OSError:
            pass

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    chunk = b" " * (1 << 20)
    try:
        while sent < total_bytes and answered_at[0] is None:
            sock.sendall(chunk[:total_bytes - sent])
            sent += min(len(chunk), total_bytes - sent)
    except OSError:  # the server closed the connection after answering
        pass
    reader.join(timeout=20)
    sock.close()
    status_line, _, rest = bytes(answer).partition(b"\r\n")
    return int(status_line.split()[1]), rest.partition(b"\r\n\r\n")[2], answered_at[0]


def test_a_400_mib_json_body_without_a_key_is_refused_before_it_is_read(server):
    total = 400 << 20
    peak = _peak_rss_bytes(server.proc.pid)
    status, body, sent_when_answered = _send_body(server.port, "/api/v1/jobs", total, "application/json")
    assert status == 401
    assert json.loads(body)["detail"] == ("an API key is required: send `Authorization: Bearer KEY` or "
                                          "`X-API-Key: KEY`")
    assert sent_when_answered < total // 4  # answered while three quarters of the body were still unsent
    assert _peak_rss_bytes(server.proc.pid) - peak < RSS_BOUND_BYTES


def test_an_upload_without_a_key_is_refused_before_anything_is_spooled(server):
    total = 40 << 20  # within the upload limit: only the missing key refuses it
    status, body, sent_when_answered = _send_body(server.port, "/api/v1/uploads", total,
                                                  "multipart/form-data; boundary=x")
    assert status == 401 and sent_when_answered < total // 4
    assert list(server.spool.iterdir()) == []
    assert list((server.data_dir / "uploads").iterdir()) == []


def test_json_bodies_over_the_cap_are_refused_declared_or_chunked(server):
    over = b"[" + b" " * DEFAULT_MAX_JSON_BYTES + b"]"
    peak = _peak_rss_bytes(server.proc.pid)
    status, body, _ = _send_body(server.port, "/api/v1/jobs", 400 << 20, "application/json", server.key)
    assert status == 413
    assert json.loads(body)["errors"] == [{"field": "body", "message": "the request body exceeds the limit of "
                                                                       f"{DEFAULT_MAX_JSON_BYTES} bytes"}]
    assert _peak_rss_bytes(server.proc.pid) - peak < RSS_BOUND_BYTES
    with server.http() as http:
        chunked = http.post("/api/v1/jobs", content=iter([over[:1000], over[1000:]]),
                            headers={"Content-Type": "application/json"})
        assert chunked.status_code == 413
        assert chunked.json()["detail"] == f"body: the request body exceeds the limit of {DEFAULT_MAX_JSON_BYTES} " \
                                           "bytes"
        # Under the cap, the same route still reads and validates the body.
        assert http.post("/api/v1/jobs", json={"kind": "zsweep", "z_um": [0, 1]}).status_code == 422


def _client_at(server, address: str, key: str) -> httpx.Client:
    """A client whose connections come from ``address`` (any 127.x.y.z reaches the server on Linux loopback)."""
    return httpx.Client(base_url=server.url, timeout=30, headers={"X-API-Key": key},
                        transport=httpx.HTTPTransport(local_address=address))


def test_failed_keys_are_throttled_per_client(server):
    wrong = "omm3d_00000000_" + "x" * 43
    with _client_at(server, "127.0.0.3", wrong) as guesser, _client_at(server, "127.0.0.4", server.key) as other:
        for _ in range(DEFAULT_MAX_AUTH_FAILURES):
            assert guesser.get("/api/v1/jobs").status_code == 401
        throttled = guesser.get("/api/v1/jobs")
        assert throttled.status_code == 429
        retry_after = int(throttled.headers["Retry-After"])
        assert 0 < retry_after <= DEFAULT_AUTH_WINDOW_S
        assert throttled.json()["detail"] == (f"too many failed authentications from 127.0.0.3; retry in "
                                              f"{retry_after} s")
        # Even the right key waits: otherwise the throttle would still tell a guesser when it guessed right.
        assert guesser.get("/api/v1/jobs", headers={"X-API-Key": server.key}).status_code == 429
        assert guesser.get("/api/v1/health").status_code == 200  # liveness needs no key and is never throttled
        # Another client, right key, same moment: unaffected.
        assert other.get("/api/v1/jobs").status_code == 200


def test_requests_without_a_key_are_not_counted_as_guesses(server):
    with _client_at(server, "127.0.0.5", "") as anonymous:
        anonymous.headers.pop("X-API-Key")
        for _ in range(DEFAULT_MAX_AUTH_FAILURES + 5):
            assert anonymous.get("/api/v1/jobs").status_code == 401
        assert anonymous.get("/api/v1/jobs", headers={"X-API-Key": server.key}).status_code == 200


def _operations(server) -> list[tuple[str, str, dict]]:
    """Every operation of the service's own OpenAPI: (method, path with its parameters filled in, operation)."""
    spec = httpx.get(f"{server.url}/api/v1/openapi.json", timeout=30).json()
    return [(method.upper(), re.sub(r"\{[^}]+\}", "x1", path), operation)
            for path, item in spec["paths"].items() for method, operation in item.items()]


def test_every_operation_of_the_openapi_needs_a_key_before_its_body_is_read(server):
    # Generated from the OpenAPI, so a route added later is covered without touching this test.
    operations = _operations(server)
    public = {("GET", "/api/v1/health")}
    assert len(operations) >= 30 and public <= {(m, p) for m, p, _ in operations}
    with httpx.Client(base_url=server.url, timeout=30) as anonymous:
        for method, path, operation in operations:
            if (method, path) in public:
                assert "security" not in operation, path
                continue
            # A body too large to be read whole: refused for the key, not for its size or its content.
            answer = anonymous.request(method, path, content=b"{" * (2 * DEFAULT_MAX_JSON_BYTES),
                                       headers={"Content-Type": "application/json"})
            assert answer.status_code == 401, (method, path, answer.text)
            assert {"400", "401", "413", "429"} <= set(operation["responses"]), (method, path)
            # The free-space check's 507 on what writes data: every POST but the instrument's commands.
            writes = method == "POST" and not path.startswith("/api/v1/instrument/")
            assert ("507" in operation["responses"]) == writes, (method, path)
            assert operation["security"], (method, path)


def test_the_throttle_forgets_failures_that_left_the_window(monkeypatch):
    import service.limits as limits
    now = [1000.0]
    monkeypatch.setattr(limits.time, "monotonic", lambda: now[0])
    throttle = limits.FailureThrottle(max_failures=3, window_s=60.0)
    for t in (0.0, 10.0, 20.0):  # three failures at 0, 10 and 20 s
        now[0] = 1000.0 + t
        assert throttle.retry_after_s("a") == 0
        throttle.failed("a")
    assert throttle.retry_after_s("a") == 40  # until the first leaves the window at 60 s
    assert throttle.retry_after_s("b") == 0
    now[0] = 1060.0
    assert throttle.retry_after_s("a") == 0  # one of three left the window: two remain
    throttle.failed("a")
    assert throttle.retry_after_s("a") == 10  # the one at 10 s leaves at 70 s
    with pytest.raises(ValueError, match=r"^max_failures: must be >= 1, got 0$"):
        limits.FailureThrottle(max_failures=0)


# -- row 10: hygiene -----------------------------------------------------------------------------------------------
def test_a_foreign_host_header_is_refused_against_dns_rebinding(server):
    # A page of evil.example whose name was rebound to 127.0.0.1 sends its own name as Host.
    with server.http() as http:
        for host in ("evil.example", f"evil.example:{server.port}", "127.0.0.1.nip.io", "[::2]"):
            for path in ("/api/v1/health", "/api/v1/jobs", "/"):
                answer = http.get(path, headers={"Host": host})
                assert (answer.status_code, answer.text) == (400, "Invalid host header"), (host, path)
        for host in (f"localhost:{server.port}", f"127.0.0.1:{server.port}", f"[::1]:{server.port}", "LOCALHOST"):
            assert http.get("/api/v1/jobs", headers={"Host": host}).status_code == 200, host


def test_the_data_directory_is_readable_by_the_service_user_only(server):
    with server.http() as http:
        tiff = b"II*\x00" + bytes(4)  # refused, but the upload's spool and the database are touched
        http.post("/api/v1/uploads", files={"file": ("a.tif", tiff, "application/octet-stream")})
    root = server.data_dir
    assert root.stat().st_mode & 0o777 == 0o700
    paths = [root, *root.rglob("*")]
    assert {p.name for p in paths} >= {"omm3d.sqlite", "jobs", "uploads", ".lock"}
    loose = {str(p.relative_to(root)): oct(p.stat().st_mode & 0o777) for p in paths if p.stat().st_mode & 0o077}
    assert loose == {}


@pytest.mark.parametrize(("text", "code"), [("a\x00b", "0000"), ("evil\u202etxt.exe", "202E"), ("\x1b[2J", "001B"),
                                            ("x\x7f", "007F"), ("a\u2066b", "2066")])
def test_control_characters_are_refused_in_labels_and_reasons(server, text, code):
    position = next(i for i, c in enumerate(text) if c in "\x00\u202e\x1b\x7f\u2066")
    message = (f"control character U+{code} at position {position} is not allowed (C0, DEL, C1 and bidirectional "
               "controls are refused)")
    with server.http() as http:
        for path, body, field in (("/api/v1/keys", {"role": "viewer", "label": text}, "label"),
                                  ("/api/v1/instrument/stop", {"reason": text}, "reason")):
            answer = http.post(path, json=body)
            assert answer.status_code == 422, answer.text
            assert answer.json()["errors"] == [{"field": field, "message": message}]
        assert not http.get("/api/v1/instrument").json()["emergency_stopped"]  # refused, not pressed


def test_an_overlong_id_is_refused_without_being_echoed(server):
    with server.http() as http:
        for path in ("/api/v1/jobs/" + "j" * 5000, "/api/v1/uploads/" + "u" * 5000 + "/x",
                     "/api/v1/jobs/x/results/" + "r" * 129):
            answer = http.get(path)
            assert answer.status_code == 404 and len(answer.content) < 300, (path[:40], answer.text[:300])
            assert answer.json()["errors"][0]["field"] == "path"
        assert http.get("/api/v1/jobs/" + "j" * 128).status_code == 404  # an id's length: an ordinary 404
        assert "j" * 128 in http.get("/api/v1/jobs/" + "j" * 128).text


def test_options_and_wrong_methods_get_the_paths_own_allow(server):
    with server.http() as http:
        for path, allowed in (("/api/v1/jobs", "GET, OPTIONS, POST"),
                              ("/api/v1/keys/k1", "DELETE, OPTIONS"),
                              ("/api/v1/instrument/stop", "OPTIONS, POST")):
            options = http.options(path)
            assert (options.status_code, options.headers["allow"], options.content) == (204, allowed, b"")
            wrong = http.request("PATCH", path)
            assert wrong.status_code == 405 and wrong.headers["allow"] == allowed
            assert wrong.json()["errors"] == [{"field": "method", "message": f"PATCH is not allowed here; allowed: "
                                                                             f"{allowed}"}]
        for method in ("OPTIONS", "GET", "POST"):
            nothing = http.request(method, "/api/v1/nothing-here")
            assert (nothing.status_code, nothing.json()["detail"], "allow" in nothing.headers) == (404, "Not Found", False)
        assert httpx.options(f"{server.url}/api/v1/jobs").status_code == 401  # the key first, as for every method


def test_the_access_log_records_paths_without_query_strings_and_serve_can_print_no_key(tmp_path):
    # `omm3d serve --no-startup-key` as a kept log would see it (the CLI's default log level writes the access log);
    # the key comes from `omm3d keys create`'s function instead.
    data_dir = tmp_path / "data"
    key, _ = create_key(data_dir, "viewer", "access-log test")
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from service.cli import main; sys.exit(main(sys.argv[1:]))", "serve",
         "--config", str(write_config(tmp_path / "head.toml")), "--port", str(port), "--data-dir", str(data_dir),
         "--no-startup-key"],
        cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        url = f"http://127.0.0.1:{port}"
        wait_for(lambda: _answers(url), 90, "the server to answer")
        assert httpx.get(f"{url}/api/v1/jobs?api_key=SECRET-IN-QUERY&limit=5", headers={"X-API-Key": key},
                         timeout=30).status_code == 200
        assert httpx.get(f"{url}/api/v1/health?token=SECRET-IN-QUERY", timeout=30).status_code == 200
    finally:
        proc.send_signal(signal.SIGTERM)
        output = proc.communicate(timeout=30)[0]
    assert "admin API key" not in output and f"serving 'test head' at {url}" in output
    assert "SECRET-IN-QUERY" not in output and "?" not in "".join(
        line for line in output.splitlines() if '"GET ' in line)
    assert re.search(r'127\.0\.0\.1:\d+ - "GET /api/v1/jobs HTTP/1\.1" 200', output), output
    assert re.search(r'127\.0\.0\.1:\d+ - "GET /api/v1/health HTTP/1\.1" 200', output), output


def _answers(url: str) -> bool:
    try:
        return httpx.get(f"{url}/api/v1/health", timeout=2).status_code == 200
    except httpx.TransportError:
        return False
