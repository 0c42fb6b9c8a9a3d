"""schemathesis against a running server (issue 18): no server error, no response outside what the OpenAPI documents.

The run is bounded for CI on a loaded 2-core machine: a fixed seed, five examples per operation and mode
(positive and negative), one worker, the examples and fuzzing phases: about 200 requests, 80-100 s with the
machine at a load average of 12. The coverage phase (every boundary and type of every field: 8729 requests,
408 s with two workers here, 0 failures) was run by hand for issue 18 and is left out of CI, and so is the
stateful phase: it links ``GET /keys/me`` to ``DELETE /keys/{key_id}`` and would revoke the key the run
authenticates with. Every request carries the admin key, so each operation is reached past its role check.

Nothing moves: the software stop is latched before the run, so the jobs it manages to submit stay queued and the
direct instrument commands answer 503, their documented answer while it is latched (503 is allowed there and
nowhere else); the stop and its reset are the two operations left out (either would change that state for the
rest of the run). The key goes in both documented headers: schemathesis would otherwise generate a bearer token
of its own, which the server checks first and counts as a failed key, and the throttle would answer 429 to the
rest of the run.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.test_api_support import ServerProcess, write_config

SEED = 18
MAX_EXAMPLES = 5
# Beyond no 5xx and the response schemas: every status, content type and header documented (issue 18 row 10 asks
# for a complete OpenAPI), and invalid data refused.
CHECKS = ("not_a_server_error,response_schema_conformance,status_code_conformance,content_type_conformance,"
          "response_headers_conformance,negative_data_rejection")
SKIPPED = r"^/api/v1/instrument/(stop|reset)$"
CONFIG = """
[[operations]]
include-path-regex = "^/api/v1/instrument/(stage/move|stage/home|light|camera/snapshot)$"
checks.not_a_server_error.expected-statuses = ["2xx", "3xx", "4xx", "503"]
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("schemathesis")
    srv = ServerProcess(root / "data", write_config(root / "head.toml", "step", 30.0)).start()
    with srv.http() as http:
        latched = http.post("/api/v1/instrument/stop", json={"reason": "schemathesis: nothing may move"})
        assert latched.status_code == 200 and latched.json()["emergency_stopped"] is True
    yield srv
    srv.stop()


def test_schemathesis_finds_no_server_error_and_no_schema_violation(server, tmp_path):
    config = tmp_path / "schemathesis.toml"
    config.write_text(CONFIG, encoding="utf-8")
    run = subprocess.run(
        [sys.executable, "-m", "schemathesis.cli", "--config-file", str(config), "run",
         f"{server.url}/api/v1/openapi.json",
         "--checks", CHECKS, "--phases", "examples,fuzzing", "--max-examples", str(MAX_EXAMPLES),
         "--seed", str(SEED), "--workers", "1", "--exclude-path-regex", SKIPPED, "--no-shrink",
         "--header", f"X-API-Key: {server.key}", "--header", f"Authorization: Bearer {server.key}",
         "--request-timeout", "60",
         "--report", "junit", "--report-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-20000:] + run.stderr[-4000:]
    with server.http() as http:  # still latched: nothing ran on the head
        assert http.get("/api/v1/instrument").json()["emergency_stopped"] is True
