"""The server's application instance certificate, made on first start and kept in the data directory.

OPC UA's signed and encrypted channels (Basic256Sha256) need the server's own certificate: a self-signed X.509
certificate whose subject alternative names carry the application URI and the host (OPC 10000-6, 6.2.2). It is
generated once (RSA 2048, valid 10 years, since a client that trusts it must not be surprised by a new one at the
next start) into ``DATA_DIR/opcua/``; the private key is readable by the service's user only (0600).
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

from asyncua.crypto import cert_gen
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID

from processing.export import atomic_path

CERT_DIR = "opcua"
CERT_FILE = "server-cert.der"
KEY_FILE = "server-key.pem"
VALID_DAYS = 3650


def server_certificate(data_dir: str | Path, application_uri: str) -> tuple[Path, Path]:
    """The certificate (DER) and private key (PEM) of ``application_uri`` under ``data_dir``, made if missing."""
    folder = Path(data_dir) / CERT_DIR
    cert_path, key_path = folder / CERT_FILE, folder / KEY_FILE
    if cert_path.is_file() and key_path.is_file():
        return cert_path, key_path
    folder.mkdir(parents=True, exist_ok=True)
    key = cert_gen.generate_private_key()
    host = socket.gethostname()
    cert = cert_gen.generate_self_signed_app_certificate(
        key, f"omm3d@{host}", {"organizationName": "omm3d"},
        [x509.UniformResourceIdentifier(application_uri), x509.DNSName(host), x509.DNSName("localhost")],
        extended=[ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH], days=VALID_DAYS)
    with atomic_path(key_path) as tmp:
        # Created 0600, so the key is never readable by others, not even for a moment.
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as handle:
            handle.write(cert_gen.dump_private_key_as_pem(key))
    with atomic_path(cert_path) as tmp:
        tmp.write_bytes(cert.public_bytes(Encoding.DER))
    return cert_path, key_path
