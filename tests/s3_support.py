"""A real S3 server for the storage tests: moto's server (``moto[server]``, pinned in the ``test`` extra) in a child
process on a free loopback port, reached over HTTP by s3fs in the service and by boto3 in the tests, an
independent client that lists, reads and corrupts objects behind the service's back.

The credentials are moto's dummies, given as the environment variables botocore reads (the service and the Dask
workers take theirs the same way): set for the test session of this pytest worker and the processes it starts.
"""

from __future__ import annotations

import os
import secrets
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import httpx
import pytest

from tests.test_api_support import ServerProcess, free_port, write_config

if TYPE_CHECKING:
    from service.client import Client

CREDENTIALS = {"AWS_ACCESS_KEY_ID": "omm3d-test", "AWS_SECRET_ACCESS_KEY": "omm3d-test-secret",
               "AWS_DEFAULT_REGION": "us-east-1"}


class S3Server:
    """moto's S3 at :attr:`endpoint_url`; :meth:`bucket` makes a fresh, empty bucket."""

    def __init__(self, log: Path) -> None:
        self.log = log
        self.port = free_port()
        self.endpoint_url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 60.0) -> "S3Server":
        with self.log.open("w") as out:
            self.proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p",
                                          str(self.port)], stdout=out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"moto server exited with {self.proc.returncode}:\n{self.log.read_text()}")
            try:
                httpx.get(f"{self.endpoint_url}/moto-api/", timeout=2)
                return self
            except httpx.TransportError:
                time.sleep(0.1)
        raise RuntimeError(f"moto server did not answer within {timeout_s} s:\n{self.log.read_text()}")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)

    def client(self):
        """A boto3 S3 client of this server."""
        import boto3

        return boto3.client("s3", endpoint_url=self.endpoint_url, **_boto_credentials())

    def bucket(self) -> str:
        name = f"omm3d-{secrets.token_hex(4)}"
        self.client().create_bucket(Bucket=name)
        return name

    def objects(self, bucket: str, prefix: str = "") -> dict[str, bytes]:
        """Key -> bytes of every object under ``prefix``, as boto3 reads them."""
        s3 = self.client()
        keys = [o["Key"] for page in s3.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix)
                for o in page.get("Contents", [])]
        return {key: s3.get_object(Bucket=bucket, Key=key)["Body"].read() for key in keys}


def _boto_credentials() -> dict[str, str]:
    return {"aws_access_key_id": CREDENTIALS["AWS_ACCESS_KEY_ID"],
            "aws_secret_access_key": CREDENTIALS["AWS_SECRET_ACCESS_KEY"],
            "region_name": CREDENTIALS["AWS_DEFAULT_REGION"]}


@contextmanager
def running_s3(log: Path) -> Iterator[S3Server]:
    server = S3Server(log).start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def s3(tmp_path_factory) -> Iterator[S3Server]:
    """The server for the test session, with its credentials in this process's environment (inherited by the
    service instances and workers the tests start)."""
    saved = {name: os.environ.get(name) for name in CREDENTIALS}
    os.environ.update(CREDENTIALS)
    try:
        with running_s3(tmp_path_factory.mktemp("s3") / "moto.log") as server:
            yield server
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@contextmanager
def storage_head(root: Path, url: str, endpoint_url: str) -> Iterator[tuple[ServerProcess, "Client"]]:
    """``omm3d serve`` of the small simulated head (data directory ``root/data``) with ``[storage] url`` and
    ``endpoint_url``, and an API client of it."""
    from service.client import Client

    config = write_config(root / "head.toml")
    config.write_text(config.read_text() + f'[storage]\nurl = "{url}"\nendpoint_url = "{endpoint_url}"\n')
    proc = ServerProcess(root / "data", config).start()
    try:
        with Client(proc.url, proc.key, timeout_s=120) as client:
            yield proc, client
    finally:
        proc.stop()
