"""The server's application instance certificate, made on first start and kept in the data directory; the
clients' trust list.

OPC UA's signed and encrypted channels (Basic256Sha256) need the server's own certificate: a self-signed X.509
certificate whose subject alternative names carry the application URI and the host (OPC 10000-6, 6.2.2). It is
generated once (RSA 2048, valid 10 years, since a client that trusts it must not be surprised by a new one at the
next start) into ``DATA_DIR/opcua/``; the private key is readable by the service's user only (0600).
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Awaitable, Callable
from pathlib import Path

from asyncua import ua
from asyncua.common.utils import ServiceError
from asyncua.crypto import cert_gen
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions
from asyncua.ua import ApplicationDescription
from cryptography import x509
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID

from processing.export import atomic_path

CERT_DIR = "opcua"
CERT_FILE = "server-cert.der"
KEY_FILE = "server-key.pem"
VALID_DAYS = 3650

log = logging.getLogger("omm3d.opcua")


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


TRUSTED_DIR = "trusted"
REVOKED_DIR = "revoked"
REJECTED_DIR = "rejected"


async def client_trust_list(data_dir: str | Path
                            ) -> Callable[[x509.Certificate, ApplicationDescription], Awaitable[None]]:
    """A certificate validator that accepts only the client application certificates an administrator trusts.

    Trusted: a certificate (DER or PEM) in ``DATA_DIR/opcua/trusted/``, or one issued by a CA certificate there,
    unrevoked by the CRLs in ``DATA_DIR/opcua/revoked/``, in its validity period, carrying the client's application
    URI and the client key usages (asyncua's ``TRUSTED_VALIDATION``). The folders follow OPC 10000-12's
    trusted/rejected split: a refused certificate is written to ``rejected/`` under its SHA-1 thumbprint, so an
    administrator trusts a new client by moving its file to ``trusted/``; the folders are read again when an
    unknown certificate arrives, so that takes no restart.
    """
    folder = Path(data_dir) / CERT_DIR
    for name in (TRUSTED_DIR, REVOKED_DIR, REJECTED_DIR):
        (folder / name).mkdir(parents=True, exist_ok=True)

    async def read_folders() -> CertificateValidator:
        store = TrustStore([folder / TRUSTED_DIR], [folder / REVOKED_DIR])
        if any((folder / TRUSTED_DIR).iterdir()):  # asyncua cannot build an empty store; an unloaded one trusts none
            await store.load()
        return CertificateValidator(CertificateValidatorOptions.TRUSTED_VALIDATION
                                    | CertificateValidatorOptions.PEER_CLIENT, store)

    validator = await read_folders()

    async def validate(certificate: x509.Certificate, application: ApplicationDescription) -> None:
        nonlocal validator
        try:
            await validator.validate(certificate, application)
            return
        except ServiceError:
            validator = await read_folders()  # an administrator may have moved the certificate to trusted/ since
        try:
            await validator.validate(certificate, application)
        except ServiceError:
            thumbprint = certificate.fingerprint(hashes.SHA1()).hex()
            with atomic_path(folder / REJECTED_DIR / f"{thumbprint}.der") as tmp:
                tmp.write_bytes(certificate.public_bytes(Encoding.DER))
            log.warning("OPC UA: client certificate %s (%s) refused; kept in %s", thumbprint,
                        application.ApplicationUri, folder / REJECTED_DIR)
            raise
    return validate
