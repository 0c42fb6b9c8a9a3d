"""Scale-out across service instances (issue 15): every part a real process on loopback.

A PostgreSQL server (tests/postgres_support.py) holds the one job store that two ``omm3d serve`` processes with
data directories of their own share: the head's instance (simulated instrument, ``[jobstore] head = "h1"``) and a
processing-only instance (``hardware = false``).

The relay between instances: a job queued for a head no instance runs, followed through the head's instance and
cancelled through the other, ends the follower's event stream with that final state.
"""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from service.client import Client
from tests.postgres_support import postgres  # noqa: F401  (the session's server, a fixture)
from tests.test_api_support import ServerProcess, wait_for, write_config

LEASE_S = 2.0
"""Short leases: the relay of another instance's jobs runs at every heartbeat, min(lease_s / 4, 1 s)."""


@pytest.fixture(scope="module")
def database(postgres):  # noqa: F811
    url = postgres.database()
    yield url
    postgres.drop(url)


def _config(path: Path, sections: str) -> Path:
    config = write_config(path, "step", 30.0)
    config.write_text(config.read_text() + sections, encoding="utf-8")
    return config


@pytest.fixture(scope="module")
def instances(tmp_path_factory, database):
    """(head, farm): the head's instance, and a processing-only one for a head of its own that no instance runs
    (``cell-2``: a hardware job submitted to it stays queued)."""
    root = tmp_path_factory.mktemp("instances")
    store = f'[jobstore]\nurl = "{database}"\nlease_s = {LEASE_S}\n'
    head = ServerProcess(root / "head-data", _config(
        root / "head.toml", store + 'head = "h1"\ninstance = "head-1"\n')).start()
    try:
        farm = ServerProcess(root / "farm-data", _config(
            root / "farm.toml", store + 'head = "cell-2"\ninstance = "farm-1"\nhardware = false\n')).start()
        try:
            yield head, farm
        finally:
            farm.stop()
    finally:
        head.stop()


def test_a_queued_job_cancelled_through_one_instance_ends_the_stream_followed_through_another(instances):
    head, farm = instances
    with Client(farm.url, farm.key) as through_farm, Client(head.url, farm.key) as through_head:
        job = through_farm.submit({"kind": "zsweep", "z_um": [0, 10, 20], "outputs": ["sff"]})  # for cell-2
        followed: list = []
        events: list = []
        follower = threading.Thread(target=lambda: followed.append(through_head.wait(job.id, on_event=events.append)),
                                    daemon=True)
        follower.start()
        # The follower's stream is open (its first event, the queued state, received) before the cancel.
        wait_for(lambda: events, 30, "the stream's first event")
        assert events[0].state == "queued"
        assert through_farm.cancel(job.id).state == "cancelled"
        # Relayed at the head's next heartbeat (every min(LEASE_S / 4, 1 s)); a few for a loaded machine.
        follower.join(10 * LEASE_S)
        assert not follower.is_alive(), "the stream followed through the head's instance did not end"
    [ended] = followed
    assert (ended.state, ended.error) == ("cancelled", "cancelled before it started")
