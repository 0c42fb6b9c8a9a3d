"""``omm3d serve``: run the service on one instrument with uvicorn."""

from __future__ import annotations

import logging

import uvicorn

from drivers.config import load_config
from drivers.instrument import Instrument
from service.app import DEFAULT_MAX_UPLOAD_BYTES, create_app
from service.auth import issue_key
from service.files import lock_data_dir
from service.store import Store

STARTUP_KEY_LABEL = "startup"


def serve(config_path: str | None, host: str = "127.0.0.1", port: int = 8000, data_dir: str = "data", *,
          startup_key: bool = True, max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES,
          log_level: str = "info") -> None:
    """Serve until interrupted. Prints the URL and, with ``startup_key``, a fresh admin key.

    Raises :class:`service.files.DataDirInUse` (a ``ValueError``) if another server runs on ``data_dir``.

    The startup key replaces the one printed at the previous start (that one is revoked), so restarts do not pile
    up admin keys; on an instrument PC whose log is kept, pass ``startup_key=False`` and create keys with
    ``omm3d keys create``.
    """
    lock_data_dir(data_dir)  # held until the process exits
    instrument = Instrument.from_config(load_config(config_path))
    key = _rotate_startup_key(data_dir) if startup_key else None
    app = create_app(instrument, data_dir, max_upload_bytes=max_upload_bytes)
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    print(f"omm3d: serving {instrument.config.name!r} at http://{host}:{port} (API docs at /docs), "
          f"data in {data_dir}", flush=True)
    if key is not None:
        print(f"omm3d: admin API key (revoked at the next start): {key}", flush=True)
    uvicorn.run(app, host=host, port=port, log_level=log_level, timeout_graceful_shutdown=5)


def _rotate_startup_key(data_dir: str) -> str:
    store = Store(data_dir)
    try:
        for old in store.keys():
            if old.label == STARTUP_KEY_LABEL and old.revoked_at is None:
                store.revoke_key(old.id)
        key, _ = issue_key(store, "admin", STARTUP_KEY_LABEL)
        return key
    finally:
        store.close()
