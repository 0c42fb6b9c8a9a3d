"""OPC UA (OPC 40100-1 Machine Vision) for the head: a second door into the service, beside the HTTP API.

:class:`service.opcua.server.OpcUaServer` is started by the application's lifespan when the instrument's
``[opcua] enabled = true`` (docs/opcua.md).
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import TYPE_CHECKING, Iterator

if TYPE_CHECKING:
    from service.deps import Service


@contextmanager
def serving(svc: "Service", http_url: str | None) -> Iterator[None]:
    """Serve OPC UA for ``svc`` while in the block, if its instrument's configuration enables it (asyncua is
    imported only then); ``http_url`` is the HTTP API's base URL, for the URLs of result files."""
    if not svc.instrument.config.opcua.enabled:
        yield
        return
    from service.opcua.server import OpcUaServer

    server = OpcUaServer(svc, svc.instrument.config.opcua, http_url=http_url)
    server.start()
    try:
        yield
    finally:
        server.stop()
