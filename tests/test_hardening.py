"""Cheap requests that used to answer 500, fail the job later or stall the server (issue 18, rows 2, 4, 7 and 8),
through a real server.

Each reproducer of the issue is sent as a client would send it and must be refused at the door with a 4xx whose
``errors`` name the field, and the exact message.
"""

from __future__ import annotations

import errno
import io
import logging
import os
import resource
import socket
import struct
import time
import zlib

import numpy as np
import pytest
import tifffile

from drivers.camera.simulated import EXPOSURE_RANGE_US, GAIN_RANGE_DB
from service.connections import DEFAULT_MAX_HEADER_BYTES, RESERVED_FDS, RateLimitedLog
from service.stacks import DEFAULT_MAX_STACK_PIXELS
from tests.test_api_support import ServerProcess, wait_for, write_config


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("hardening")
    srv = ServerProcess(root / "data", write_config(root / "head.toml", "step", 30.0), max_upload_bytes=8 << 20)
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture
def http(server):
    with server.http() as client:
        yield client


def _refused(answer, status: int, field: str) -> str:
    """The message of a refusal with ``status`` that names ``field`` (and only it)."""
    assert answer.status_code == status, answer.text
    body = answer.json()
    assert [e["field"] for e in body["errors"]] == [field], body
    return body["errors"][0]["message"]


# -- row 4: HTTP 500 before -----------------------------------------------------------------------------------------
def test_a_subnormal_z_step_is_refused_naming_z_um(http):
    # 1 / 5e-324 is infinite: counting the slices overflowed int() (OverflowError, HTTP 500).
    answer = http.post("/api/v1/jobs", json={"kind": "zsweep", "z_um": {"start": 0, "stop": 1, "step": 5e-324}})
    assert _refused(answer, 422, "z_um") == "step 5e-324 µm is too small for the range; at most 1000 slices are " \
                                            "allowed"


def test_an_offset_beyond_sqlite_integers_is_refused_naming_offset(http):
    answer = http.get("/api/v1/jobs", params={"offset": 2**63})
    assert _refused(answer, 422, "offset") == "Input should be less than or equal to 2147483647"
    assert http.get("/api/v1/jobs", params={"offset": 2**31 - 1}).json()["items"] == []


@pytest.mark.parametrize(("field", "value", "message"), [
    ("exposure_us", 1e12, f"1e+12 µs is outside the camera's range {EXPOSURE_RANGE_US[0]:g}..{EXPOSURE_RANGE_US[1]:g} "
                          "µs"),
    ("gain_db", 1e9, f"1e+09 dB is outside the camera's range {GAIN_RANGE_DB[0]:g}..{GAIN_RANGE_DB[1]:g} dB"),
])
def test_camera_settings_beyond_the_camera_are_refused_in_a_snapshot_and_at_job_submission(http, field, value,
                                                                                           message):
    snapshot = http.get("/api/v1/instrument/camera/snapshot", params={field: value})
    assert _refused(snapshot, 422, field) == message
    submitted = http.post("/api/v1/jobs", json={"kind": "zsweep", "z_um": [0, 5, 10], field: value})
    assert _refused(submitted, 422, field) == message
    assert http.get("/api/v1/jobs").json()["total"] == 0  # refused, not queued to fail later
    inside = http.get("/api/v1/instrument/camera/snapshot", params={field: EXPOSURE_RANGE_US[0] * 100
                                                                    if field == "exposure_us" else GAIN_RANGE_DB[1]})
    assert inside.status_code == 200 and inside.content.startswith(b"\x89PNG")


def _upload(http, name: str, content: bytes):
    return http.post("/api/v1/uploads", files={"file": (name, content, "application/octet-stream")})


def _tiff(stack: np.ndarray, **kwargs) -> bytes:
    buffer = io.BytesIO()
    tifffile.imwrite(buffer, stack, photometric="minisblack", **kwargs)
    return buffer.getvalue()


def _garbled(tiff: bytes, page: int) -> bytes:
    """``tiff`` with the first bytes of ``page``'s compressed data zeroed (its zlib header destroyed)."""
    with tifffile.TiffFile(io.BytesIO(tiff)) as tif:
        start = tif.pages[page].dataoffsets[0]
    return tiff[:start] + bytes(8) + tiff[start + 8:]


def test_broken_tiffs_are_refused_naming_file(http):
    good = _tiff(np.arange(5 * 16 * 16, dtype=np.uint16).reshape(5, 16, 16), compression="zlib")
    cases = {
        "junk.tif": (b"II*\x00junk", "unreadable tiff file: it has no readable page"),
        # The first IFD's offset points 1 MB past the end of a 8-byte file.
        "bad-ifd.tif": (b"II*\x00" + struct.pack("<I", 1 << 20), "unreadable tiff file: it has no readable page"),
        # The last slice's compressed data cut short (its IFD, written before it, is intact).
        "cut.tif": (good[:-40], "page 4's data runs past the end of the file: the file is truncated"),
        "garbled.tif": (_garbled(good, page=2), "unreadable tiff file: error: Error -3 while decompressing data: "
                                                "unknown compression method"),
    }
    for name, (content, message) in cases.items():
        assert _refused(_upload(http, name, content), 422, "file") == message, name
    assert _upload(http, "good.tif", good).json()["shape"] == [5, 16, 16]


def test_truncated_and_non_finite_stacks_are_refused_at_upload(http):
    stack = np.random.default_rng(7).random((4, 12, 12), dtype=np.float32)
    buffer = io.BytesIO()
    np.save(buffer, stack)
    npy = buffer.getvalue()
    assert _refused(_upload(http, "cut.npy", npy[:-100]), 422, "file") == \
        "unreadable npy file: ValueError: mmap length is greater than file size"
    holes = stack.copy()
    holes[2, 5, 5] = np.nan
    buffer = io.BytesIO()
    np.save(buffer, holes)
    expected = "slice 2 holds NaN or infinite values; a focus stack needs finite intensities"
    assert _refused(_upload(http, "nan.npy", buffer.getvalue()), 422, "file") == expected
    holes[2, 5, 5] = np.inf
    assert _refused(_upload(http, "inf.tif", _tiff(holes)), 422, "file") == expected
    uncompressed = _tiff(stack)
    # Uncompressed and contiguous: the IFDs follow the pixels, so a cut file loses an IFD.
    assert _refused(_upload(http, "cut.tif", uncompressed[:-300]), 422, "file").startswith("unreadable tiff file: ")
    assert _upload(http, "ok.tif", uncompressed).json()["dtype"] == "float32"


# -- row 2: a small file that decodes to gigabytes -----------------------------------------------------------------
def test_a_zlib_bomb_is_refused_before_decoding(http, server):
    tile = zlib.compress(bytes(1024 * 1024))  # one 1024x1024 tile of zeros, 1 kB compressed, reused
    side = 20 * 1024
    buffer = io.BytesIO()
    tifffile.imwrite(buffer, data=iter([tile] * (3 * 20 * 20)), shape=(3, side, side), dtype=np.uint8,
                     tile=(1024, 1024), compression="zlib", photometric="minisblack")
    assert len(buffer.getvalue()) < 2 << 20  # 1.3 MB on the wire, 1.26 G pixels decoded
    kept = set((server.data_dir / "uploads").iterdir())
    answer = _upload(http, "bomb.tif", buffer.getvalue())
    assert _refused(answer, 413, "file") == (f"the stack decodes to {3 * side * side} pixels (3x{side}x{side}); "
                                             f"at most {DEFAULT_MAX_STACK_PIXELS} are accepted")
    assert set((server.data_dir / "uploads").iterdir()) == kept  # nothing kept of it


def test_more_pages_than_slices_are_refused_without_reading_them_all(http):
    # 5000 pages of 3x3: the page walk stops after the 1001st (issue 18 row 1: 100 000 pages blocked 9 min).
    buffer = io.BytesIO()
    with tifffile.TiffWriter(buffer) as tif:
        for _ in range(5000):
            tif.write(np.zeros((3, 3), np.uint8), photometric="minisblack", contiguous=False)
    assert _refused(_upload(http, "pages.tif", buffer.getvalue()), 422, "file") == \
        "more than 1000 pages; between 3 and 1000 are needed"


# -- row 7: a connection flood -------------------------------------------------------------------------------------
FLOOD_NOFILE = 256  # the server's open-files limit in these tests: its default connection cap is 256 - 192


def _lower_nofile() -> None:
    resource.setrlimit(resource.RLIMIT_NOFILE, (FLOOD_NOFILE, FLOOD_NOFILE))


def _idle_connections(port: int, count: int) -> list[socket.socket]:
    """``count`` connections that never send a byte (each connect is accepted by the kernel's backlog at once)."""
    sockets = []
    for _ in range(count):
        sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        sock.setblocking(False)
        sockets.append(sock)
    return sockets


def _closed_by_server(sock: socket.socket) -> bool:
    try:
        return sock.recv(1) == b""
    except BlockingIOError:
        return False
    except ConnectionResetError:
        return True


@pytest.fixture(scope="module")
def flooded(tmp_path_factory):
    root = tmp_path_factory.mktemp("flood")
    srv = ServerProcess(root / "data", write_config(root / "head.toml", "step", 30.0),
                        serve_kwargs={"header_timeout_s": 2.0}, preexec_fn=_lower_nofile).start()
    sockets: list[socket.socket] = []
    yield srv, sockets
    for sock in sockets:
        sock.close()
    srv.stop()


def test_idle_connections_beyond_the_open_files_limit_leave_health_and_the_stop_answering(flooded):
    srv, sockets = flooded
    sockets += _idle_connections(srv.port, 2 * FLOOD_NOFILE)  # 512 idle connections against 256 descriptors
    # Answers at all: before, the stop timed out (10 s) because accept() failed with EMFILE.
    with srv.http() as http:
        assert http.get("/api/v1/health", timeout=5).status_code == 200
        stopped = http.post("/api/v1/instrument/stop", json={"reason": "flood"}, timeout=5)
        assert stopped.status_code == 200 and stopped.json()["emergency_stopped"]
        assert http.post("/api/v1/instrument/reset", timeout=5).status_code == 200
    # Beyond the cap the connections that waited longest were closed at once; the rest after the header timeout.
    assert sum(map(_closed_by_server, sockets)) >= 2 * FLOOD_NOFILE - (FLOOD_NOFILE - RESERVED_FDS)
    wait_for(lambda: all(map(_closed_by_server, sockets)), 30, "the header timeout to close every idle connection")
    log = srv.log()
    assert "Too many open files" not in log and "Traceback" not in log, log


def test_headers_growing_beyond_the_header_limit_are_refused(flooded):
    srv, _ = flooded
    # Headers that never end: the server must not buffer them for ever (h11 refuses an incomplete request larger
    # than the limit).
    with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as sock:
        sock.sendall(b"GET /api/v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Padding: " + b"x" * 2 * DEFAULT_MAX_HEADER_BYTES)
        # The answer closes the connection; its head and body may arrive in separate segments.
        answer = b"".join(iter(lambda: sock.recv(4096), b""))
    assert answer.startswith(b"HTTP/1.1 400 ") and answer.endswith(b"Invalid HTTP request received."), answer
    with srv.http() as http:
        assert http.get("/api/v1/health").status_code == 200


def test_too_many_open_files_is_logged_once_per_interval_with_a_count():
    log = logging.getLogger("omm3d.test.ratelimit")
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    log.addHandler(handler)
    log.propagate = False
    limiter = RateLimitedLog(interval_s=0.2)
    handler.addFilter(limiter)
    try:
        error = OSError(errno.EMFILE, os.strerror(errno.EMFILE))
        for _ in range(50):
            log.error("socket.accept() out of system resource", exc_info=error)
        log.warning("an unrelated warning")
        time.sleep(0.25)  # past the interval
        log.error("socket.accept() out of system resource", exc_info=error)
    finally:
        log.removeHandler(handler)
    assert stream.getvalue().splitlines() == [
        "socket.accept() out of system resource: [Errno 24] Too many open files",
        "an unrelated warning",
        "socket.accept() out of system resource: [Errno 24] Too many open files (49 more suppressed in the previous "
        "0.2 s)",
    ]
