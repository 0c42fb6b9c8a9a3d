"""A lost stage, LED controller or camera comes back (issue 18 row 5): the emulators on real TCP sockets, killed and
started again on the same port, as a controller behind an Ethernet-serial converter is power-cycled; the GenICam
camera through the real viky.cti producer, its image acquirers destroyed underneath it and the device held by
another client while the instrument tries to get it back.

The sweep that was running when a device went fails loudly (raw data kept, light off); afterwards status shows the
device lost, commands fail naming it, and once the device is back the next job succeeds without a restart of
the service. The reconnection back-off is bounded, and an outage is logged once, not once per attempt.
"""

from __future__ import annotations

import json
import logging
import re
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import pytest

from api_schemas import Job
from api_schemas.jobs import ZSweepSpec
from drivers.camera.base import Roi
from drivers.camera.genicam import GenicamCamera, bundled_cti, harvester_for
from drivers.config import load_config
from drivers.emulation import EmulatorServer, make_emulator
from drivers.errors import ConnectionLost, NotConnected
from drivers.instrument import Instrument
from drivers.link import RECONNECT_FIRST_S, RECONNECT_MAX_S
from drivers.stage.gcs import GcsStage
from service.acquire import RawWriter, acquire_zsweep
from service.client import Client
from tests.test_api_support import REPO, ServerProcess, free_port, wait_for, write_config


class StageProcess:
    """``omm3d emulate stage --tcp PORT`` in a child process, so that it can be killed with SIGKILL."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.url = f"socket://127.0.0.1:{port}"
        self.proc: subprocess.Popen | None = None

    def start(self) -> "StageProcess":
        code = f"from drivers.emulation import serve; serve('stage', pty=False, tcp_port={self.port})"
        self.proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()  # printed once it listens
        assert line.startswith("stage emulator: socket://"), line
        return self

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    root = tmp_path_factory.mktemp("reconnect")
    stage = StageProcess(free_port()).start()
    light = EmulatorServer(make_emulator("light"), tcp_port=0).start()
    config = write_config(root / "head.toml", "step", 30.0, stage=f'backend = "gcs"\nport = "{stage.url}"',
                          light=f'backend = "pe"\nport = "{light.url}"')
    parts = SimpleNamespace(server=ServerProcess(root / "data", config).start(), stage=stage, light=light)
    try:
        yield parts  # a test that restarts the light emulator puts the new one here
    finally:
        parts.server.stop()
        parts.stage.kill()
        parts.light.stop()


def _log_lines(server: ServerProcess, pattern: str) -> list[str]:
    return [line for line in server.output if re.search(pattern, line)]


def _sweep_losing(client: Client, lose) -> Job:
    """A long sweep that loses a device (``lose()``) once three slices are in; returns the job as it ended."""
    job = client.submit({"kind": "zsweep", "z_um": {"start": 0, "stop": 300, "step": 1}, "light": {"A": 70}})
    # Polled; the timeouts are for a loaded 2-core machine (the sweep homes and acquires in seconds).
    wait_for(lambda: client.job(job.id).progress.done >= 3, 120, "the sweep to acquire over TCP")
    lose()
    failed = wait_for(lambda: (j := client.job(job.id)).state != "running" and j, 60, "the job to fail")
    assert failed.state == "failed"
    return failed


def test_a_killed_stage_fails_its_sweep_and_the_next_job_after_its_return_succeeds(head):
    server, stage, light = head.server, head.stage, head.light
    with Client(server.url, server.key) as client, server.http() as http:
        job = failed = _sweep_losing(client, stage.kill)
        assert failed.error.startswith(f"stage: link to {stage.url} lost: "), failed.error
        assert "slices were acquired and are kept as raw data" in failed.error
        raw = server.data_dir / "jobs" / job.id / "raw"
        kept = json.loads((raw / "acquisition.json").read_text())["slices"]
        assert len(kept) >= 3 and all((raw / s["file"]).exists() for s in kept)
        assert not any(ch.on for ch in light.emulator.model.status().values())  # the light is off

        health = http.get("/api/v1/instrument").json()["health"]
        assert health["light"] == {"ok": True, "message": "", "connected": True, "lost_since": None,
                                   "reconnect_attempts": 0, "retry_in_s": 0.0}
        lost = health["stage"]
        assert not lost["ok"] and not lost["connected"] and lost["lost_since"] <= time.time()
        assert 0 <= lost["retry_in_s"] <= RECONNECT_MAX_S
        moved = http.post("/api/v1/instrument/stage/move", json={"z_um": 10})
        assert moved.status_code == 502 and f"stage: link to {stage.url} lost" in moved.json()["detail"]
        refused = http.post("/api/v1/instrument/reconnect")
        assert refused.status_code == 502
        assert re.fullmatch(rf"stage: link to {stage.url} lost [\d.]+ s ago; reconnection attempt \d+ failed: "
                            rf"cannot open {stage.url}: .*Connection refused.* \(command 'reconnect'\)",
                            refused.json()["detail"]), refused.json()["detail"]

        stage.start()  # a fresh controller on the same port: unreferenced, default velocity
        again = client.submit({"kind": "zsweep", "z_um": {"start": -10, "stop": 40, "step": 5}, "light": {"A": 70}})
        done = wait_for(lambda: (j := client.job(again.id)).state not in ("queued", "running") and j, 120,
                        "the next job to end")
        assert done.state == "succeeded", done.error
        assert "the stage was not referenced; it was homed before the acquisition" in done.warnings
        status = http.get("/api/v1/instrument").json()
        assert all(h["ok"] and h["connected"] for h in status["health"].values()), status["health"]
        assert status["stage"]["referenced"] and status["stage"]["velocity_um_s"] == pytest.approx(5000.0)
    # One line when the outage began and one when it ended, however many attempts were made in between.
    assert len(_log_lines(server, rf"omm3d\.devices: stage: link to {stage.url} lost")) == 1, server.log()
    assert len(_log_lines(server, r"omm3d\.devices: stage: reconnected to ")) == 1, server.log()


def test_a_light_controller_lost_mid_sweep_fails_the_sweep_naming_it(head):
    # The light is set once, before the first frame: without a check the rest of the sweep would be taken in the
    # dark and the job would succeed on frames that measure nothing.
    server, light = head.server, head.light
    port = int(light.url.rsplit(":", 1)[1])
    with Client(server.url, server.key) as client, server.http() as http:
        job = failed = _sweep_losing(client, light.stop)
        assert failed.error.startswith(f"light: link to {light.url} lost"), failed.error
        assert "slices were acquired and are kept as raw data" in failed.error
        kept = json.loads((server.data_dir / "jobs" / job.id / "raw" / "acquisition.json").read_text())["slices"]
        assert len(kept) >= 3
        head.light = EmulatorServer(make_emulator("light"), tcp_port=port).start()
        assert http.post("/api/v1/instrument/reconnect").status_code == 200


def test_the_operator_reconnects_a_restarted_light_controller(head):
    server, light = head.server, head.light
    port = int(light.url.rsplit(":", 1)[1])
    with server.http() as http:
        assert http.post("/api/v1/instrument/light", json={"channels": {"B": 40}}).status_code == 200
        light.stop()
        health = wait_for(lambda: not (h := http.get("/api/v1/instrument").json()["health"]["light"])["connected"]
                          and h, 30, "the status to show the light lost")
        assert health["message"].startswith(f"light: link to {light.url} lost")
        head.light = restarted = EmulatorServer(make_emulator("light"), tcp_port=port).start()
        answer = http.post("/api/v1/instrument/reconnect")
        assert answer.status_code == 200, answer.text
        assert answer.json()["health"]["light"]["connected"]
        # A restarted controller has every LED off; the driver learnt its channels again and drives it.
        assert answer.json()["light"]["B"] == {"on": False, "intensity_pct": 0.0}
        assert http.post("/api/v1/instrument/light", json={"channels": {"B": 40}}).status_code == 200
        assert restarted.emulator.model.status()["B"].on


def test_reconnection_backs_off_and_restores_the_velocity(caplog):
    port = free_port()
    server = EmulatorServer(make_emulator("stage"), tcp_port=port).start()
    stage = GcsStage(f"socket://127.0.0.1:{port}", timeout_s=0.5)
    caplog.set_level(logging.DEBUG, logger="omm3d.devices")
    try:
        stage.open()
        stage.set_velocity_um_s(1234.0)
        server.stop()
        with pytest.raises(ConnectionLost, match="link to .* lost"):
            for _ in range(3):  # the first write may still be accepted by the socket; its answer never comes
                stage.position_um()
        # A status poll as fast as it can go for 1.2 s: attempts at 0, 0.25 and 0.75 s, the next not before 1.75.
        deadline = time.monotonic() + 1.2
        while time.monotonic() < deadline:
            with pytest.raises(ConnectionLost):
                stage.reconnect(wait_for_backoff=True)
        state = stage.connection()
        assert 2 <= state.attempts <= 3 and not state.connected  # 2: the loop was starved by a loaded machine
        assert 0 < state.retry_in_s <= RECONNECT_FIRST_S * 2 ** (state.attempts - 1)
        with pytest.raises(NotConnected, match="not reconnected yet .*Connection refused"):
            stage.move_to(10.0)
        server = EmulatorServer(make_emulator("stage"), tcp_port=port).start()
        stage.reconnect()  # an operator's attempt does not wait for the back-off
        assert stage.connection().connected and stage.velocity_um_s() == pytest.approx(1234.0)
        assert not stage.is_referenced()  # restarted: homing is left to the job or the operator
    finally:
        stage.close()
        server.stop()
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2 and "lost" in warnings[0], warnings
    assert re.fullmatch(r"stage: reconnected to socket://\S+ after [\d.]+ s \(\d failed attempts\)", warnings[1])


# -- the GenICam camera --------------------------------------------------------------------------------------------
CTI = bundled_cti()
VIKY_DEVICE = "VikyTL_DEV_blue"
VIKY_NAME = r"device #2 \(serial '2', id 'VikyTL_DEV_blue'\)"


@pytest.fixture
def viky_head(tmp_path):
    """An instrument with the genicam backend on viky.cti (simulated stage and light), open."""
    config = tmp_path / "viky.toml"
    config.write_text(f'[camera]\nbackend = "genicam"\ncti = "{CTI}"\ndevice = "{VIKY_DEVICE}"\n', encoding="utf-8")
    head = Instrument.from_config(load_config(str(config)))
    head.open()
    try:
        yield head
    finally:
        head.close()
    assert harvester_for(CTI) is None, "closing the instrument releases the producer"


def _destroy_acquirers() -> None:
    # The device as the camera sees it when it goes away: harvesters destroys its image acquirers underneath it.
    for ia in harvester_for(CTI).image_acquirers:
        ia.destroy()


def _sweep(head: Instrument, raw_dir, job_id: str, on_slice=lambda record, image: None):
    spec = ZSweepSpec(z_um={"start": 0, "stop": 50, "step": 5}, light={"A": 70})
    return acquire_zsweep(head, job_id, spec, RawWriter(raw_dir, {}), on_slice, lambda: False, lambda text: None)


def test_a_camera_lost_mid_sweep_fails_it_and_the_next_session_finds_it_with_its_settings(viky_head, tmp_path,
                                                                                           caplog):
    head = viky_head
    caplog.set_level(logging.DEBUG, logger="omm3d.devices")
    head.camera.configure(roi=Roi(0, 0, 320, 240))

    def lose_after_three(record, image):
        if record.index == 2:
            _destroy_acquirers()

    with pytest.raises(ConnectionLost, match=rf"^camera: {VIKY_NAME} is gone; reconnect\(\) or open\(\) "
                                           r"connects it again \(command 'grab'\)$") as err:
        _sweep(head, tmp_path / "lost", "j_lost", lose_after_three)
    assert err.value.command == "grab"
    record = json.loads((tmp_path / "lost" / "acquisition.json").read_text())
    assert not record["complete"] and record["stopped_because"] == str(err.value)
    assert [s["index"] for s in record["slices"]] == [0, 1, 2]
    assert all((tmp_path / "lost" / s["file"]).exists() for s in record["slices"])
    assert not any(st.on for st in head.light.state().values())  # it was at 70 % until the session ended
    assert not head.stage.is_moving()

    # Another client takes the device before the instrument gets it back: every attempt fails, "in use".
    rival = GenicamCamera(CTI, device=VIKY_DEVICE)
    rival.open()
    try:
        lost = head.status().health["camera"]
        assert (lost.ok, lost.connected, lost.reconnect_attempts) == (False, False, 1)
        assert time.time() - 60 < lost.lost_since <= time.time()
        assert 0 < lost.retry_in_s <= RECONNECT_FIRST_S
        assert re.fullmatch(rf"camera: link to {VIKY_NAME} lost [\d.]+ s ago and not reconnected yet \(device "
                            rf"{VIKY_NAME[len('device '):]} is in use .*\) \(command 'info'\)", lost.message), \
            lost.message
        # Status polled as fast as it goes for 1.2 s: attempts at 0, 0.25 and 0.75 s, the next not before 1.75 s.
        deadline = time.monotonic() + 1.2
        while time.monotonic() < deadline:
            polled = head.status().health["camera"]
        assert 2 <= polled.reconnect_attempts <= 3 and not polled.connected  # 2: a starved loop on a loaded machine
        assert 0 < polled.retry_in_s <= RECONNECT_FIRST_S * 2 ** (polled.reconnect_attempts - 1)
        still = head.reconnect("operator")  # the operator's attempt does not wait for the back-off
        assert list(still) == ["camera"] and f"attempt {polled.reconnect_attempts + 1} failed" in str(still["camera"])
    finally:
        rival.close()

    slices = _sweep(head, tmp_path / "again", "j_again")  # its session reconnects the camera first
    assert len(slices) == 11
    assert slices[0].frame["height"] == 240 and slices[0].frame["width"] == 320  # the ROI in force before
    health = head.status().health["camera"]
    assert (health.ok, health.connected, health.lost_since, health.reconnect_attempts) == (True, True, None, 0)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2, warnings  # one when the outage began, one when it ended, whatever the attempts
    assert re.fullmatch(rf"camera: link to {VIKY_NAME} lost \(.*, command 'grab'\); reconnecting when it is next "
                        r"used", warnings[0]), warnings[0]
    assert re.fullmatch(rf"camera: reconnected to {VIKY_NAME} after [\d.]+ s \(\d failed attempts\)", warnings[1])


def test_a_camera_lost_while_idle_is_found_again_by_the_next_status_read(viky_head):
    head = viky_head
    head.camera.configure(roi=Roi(0, 0, 200, 100))
    _destroy_acquirers()
    assert head.camera.connection().lost_since is not None  # found lost without a call that fails
    status = head.status()
    assert status.health["camera"].ok and status.health["camera"].connected
    assert status.camera["settings"]["roi"] == {"offset_x": 0, "offset_y": 0, "width": 200, "height": 100}
    assert head.camera.grab(1)[0].image.shape == (100, 200)


def test_a_simulated_camera_is_always_connected(tmp_path):
    head = Instrument.from_config(load_config(None))
    assert head.camera.connection().connected
    head.camera.reconnect(wait_for_backoff=True)  # nothing to reconnect: no error, nothing opened
    assert head.camera.connection().lost_since is None
