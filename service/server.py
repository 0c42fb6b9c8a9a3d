"""``omm3d serve``: run the service on one instrument with uvicorn."""

from __future__ import annotations

import ctypes
import logging
import os
import socket

import uvicorn
from starlette.middleware.trustedhost import TrustedHostMiddleware

from drivers.config import JobStoreConfig, load_config
from drivers.instrument import Instrument
from service.app import DEFAULT_MAX_UPLOAD_BYTES, create_app
from service.auth import issue_key
from service.diskspace import DEFAULT_MIN_FREE_BYTES, make_reserve
from service.connections import (BACKLOG, DEFAULT_HEADER_TIMEOUT_S, DEFAULT_KEEP_ALIVE_S, DEFAULT_MAX_HEADER_BYTES,
                                 RateLimitedLog, default_max_connections, guarded_protocol)
from service.files import lock_data_dir
from service.store import Store

STARTUP_KEY_LABEL = "startup"
MMAP_THRESHOLD_BYTES = 64 << 20
"""Blocks below this come from glibc's heap, not from a fresh mapping each (a 768 x 576 float32 frame is 1.7 MiB)."""
TRIM_THRESHOLD_BYTES = 256 << 20
"""Free heap memory up to this stays with the process for the next sweep instead of going back to the kernel."""
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameter numbers (malloc.h)


def keep_freed_memory() -> bool:
    """Let this process reuse the frame-sized temporaries of processing instead of faulting in fresh pages for each.

    glibc maps large blocks anew and trims the heap's top when they are freed, so every sweep's temporaries (tens
    of frames) cost page faults again; in this sandbox that was about a fifth of the processing's CPU time
    (bench/bench_allocator.py, docs/benchmarks.md). A process-wide choice, so it is made here, where the service
    starts, not in the processing library. Where the environment sets glibc's own ``MALLOC_MMAP_THRESHOLD_`` or
    ``MALLOC_TRIM_THRESHOLD_``, that is left as it is. Returns whether the thresholds were set (not on a C library
    without glibc's ``mallopt``)."""
    if os.environ.keys() & {"MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"}:
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library this process runs on
    except (OSError, AttributeError):
        return False
    return mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1 and mallopt(_M_TRIM_THRESHOLD,
                                                                             TRIM_THRESHOLD_BYTES) == 1


def serve(config_path: str | None, host: str = "127.0.0.1", port: int = 8000, data_dir: str = "data", *,
          startup_key: bool = True, max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES,
          log_level: str = "info", max_connections: int | None = None,
          header_timeout_s: float = DEFAULT_HEADER_TIMEOUT_S, keep_alive_s: float = DEFAULT_KEEP_ALIVE_S,
          max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES, allowed_hosts: list[str] | None = None,
          min_free_bytes: int = DEFAULT_MIN_FREE_BYTES) -> None:
    """Serve until interrupted. Prints the URL and, with ``startup_key``, a fresh admin key.

    Raises :class:`service.files.DataDirInUse` (a ``ValueError``) if another server runs on ``data_dir``.

    ``max_connections`` (default :func:`service.connections.default_max_connections`, from the open-files limit)
    and ``header_timeout_s`` bound what idle connections may hold (:func:`service.connections.guarded_protocol`),
    ``keep_alive_s`` is uvicorn's keep-alive timeout and ``max_header_bytes`` h11's limit on a request's line and
    headers (400 beyond it). ``allowed_hosts`` are the ``Host`` names the server answers to (400 otherwise, against
    DNS rebinding); by default the loopback names and the bound host (for a wildcard address also this PC's name
    and addresses); ``["*"]`` turns the check off. Files are created owner-only (umask 077, data directory 0700).
    A job or upload that would leave less than ``min_free_bytes`` free in the data directory is refused with 507.

    The startup key replaces the one printed at the previous start (that one is revoked), so restarts do not pile
    up admin keys; on an instrument PC whose log is kept, pass ``startup_key=False`` and create keys with
    ``omm3d keys create``.
    """
    # The data directory holds measurements and key hashes: readable by the service's user only.
    os.umask(0o077)
    keep_freed_memory()
    lock_data_dir(data_dir)  # held until the process exits
    os.chmod(data_dir, 0o700)
    make_reserve(data_dir)  # service.diskspace: room to record a job's failure on a full disk
    instrument = Instrument.from_config(load_config(config_path))
    key = _rotate_startup_key(data_dir, instrument.config.jobstore) if startup_key else None
    app = create_app(instrument, data_dir, http_url=f"http://{host}:{port}", max_upload_bytes=max_upload_bytes,
                     min_free_bytes=min_free_bytes)
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    print(f"omm3d: serving {instrument.config.name!r} at http://{host}:{port} (API docs at /docs), "
          f"data in {data_dir}", flush=True)
    if key is not None:
        print(f"omm3d: admin API key (revoked at the next start): {key}", flush=True)
    limit = max_connections or default_max_connections()
    hosts = allowed_hosts or default_allowed_hosts(host)
    # uvicorn's limit_concurrency is not used: it answers 503 to a request beyond it but never closes a connection
    # that sends none, which is what exhausted the file descriptors; the guarded protocol does that.
    config = uvicorn.Config(TrustedHostMiddleware(app, allowed_hosts=hosts, www_redirect=False), host=host,
                            port=port, log_level=log_level, timeout_graceful_shutdown=5, timeout_keep_alive=keep_alive_s,
                            h11_max_incomplete_event_size=max_header_bytes, backlog=BACKLOG,
                            http=guarded_protocol(max_connections=limit, header_timeout_s=header_timeout_s))
    RateLimitedLog().install("uvicorn", "uvicorn.error", "uvicorn.access")  # after uvicorn.Config set up logging
    logging.getLogger("uvicorn.access").addFilter(path_only)
    uvicorn.Server(config).run()


def path_only(record: logging.LogRecord) -> bool:
    """Drop the query string from an access-log record: a client may put a key or a token there (``?api_key=``),
    and the log is kept. uvicorn logs the client address, method, path with query, HTTP version and status."""
    if isinstance(record.args, tuple):
        record.args = tuple(arg.partition("?")[0] if isinstance(arg, str) else arg for arg in record.args)
    return True


def default_allowed_hosts(host: str) -> list[str]:
    """The ``Host`` names a server bound to ``host`` answers to by default: the loopback names, ``host`` itself
    and, for a wildcard address, this PC's name, full name and addresses."""
    names = {"localhost", "127.0.0.1", "[::1]", f"[{host}]" if ":" in host else host}  # as a Host header writes them
    if host in ("0.0.0.0", "::", ""):
        fqdn = socket.getfqdn()
        names |= {socket.gethostname(), fqdn}
        try:
            names |= set(socket.gethostbyname_ex(fqdn)[2])
        except OSError:  # a PC whose own name does not resolve
            pass
    return sorted(name.lower() for name in names if name)


def _rotate_startup_key(data_dir: str, jobstore: JobStoreConfig) -> str:
    store = Store.configured(data_dir, jobstore)
    # Instances sharing a database each rotate their own startup key, not each other's.
    label = STARTUP_KEY_LABEL if store.backend == "sqlite" else f"{STARTUP_KEY_LABEL} {store.instance}"
    try:
        for old in store.keys():
            if old.label == label and old.revoked_at is None:
                store.revoke_key(old.id)
        key, _ = issue_key(store, "admin", label)
        return key
    finally:
        store.close()
