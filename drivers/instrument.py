"""The measuring head as one object: camera, Z-stage and light, composed from the configuration.

Only one client drives the hardware at a time: a job (or a CLI command) takes :meth:`Instrument.session`, which
holds the hardware lock for its duration. Status and emergency stop never take the lock, so an operator can always
see the head and stop it, even while a job holds it.

A camera, stage or light controller whose link was lost (cable, power cycle, a restarted emulator, a GenICam device
gone from its producer) is reconnected between uses, never within one: when a session starts (a job or a direct
command: an attempt at once), when the status is read (with the bounded back-off of :class:`drivers.link.Outage`)
and by :meth:`Instrument.reconnect` (the operator's action). A session that was running when the link went fails
with the device's ``ConnectionLost``; the next one finds the device again.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterator

from drivers.camera.base import Camera
from drivers.config import InstrumentConfig
from drivers.errors import ConnectionLost, DeviceError
from drivers.light.base import Light
from drivers.link import LinkState
from drivers.stage.base import Stage


class InstrumentBusy(DeviceError):
    """Another client holds the hardware."""


class EmergencyStopped(DeviceError):
    """The emergency stop was pressed; the hardware is stopped and dark until :meth:`Instrument.reset` is called."""


@dataclass
class DeviceHealth:
    """Whether a device answered the status read; for a lost link (``connected`` false) since when it is lost
    (``lost_since``, ``time.time()``), how many reconnection attempts failed and when a status read tries again."""

    ok: bool
    message: str = ""
    connected: bool = True
    lost_since: float | None = None
    reconnect_attempts: int = 0
    retry_in_s: float = 0.0


@dataclass
class InstrumentStatus:
    name: str
    owner: str | None
    emergency_stopped: bool
    emergency_reason: str
    stage: dict | None
    light: dict | None
    camera: dict | None
    health: dict[str, DeviceHealth] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class MoveStatus:
    """A stage move that has started (ophyd's status object): where it goes and how long it may take.

    ``timeout_s`` is the instrument's one rule for a move: twice the travel time at the stage's velocity, plus the
    controller's reply timeout (a servo that has not settled by then has a fault).
    """

    stage: Stage
    target_um: float
    timeout_s: float

    def wait(self) -> None:
        """Block until the axis is on target and settled; :class:`~drivers.errors.DeviceTimeout` past the
        timeout."""
        self.stage.wait_on_target(self.timeout_s)


class Instrument:
    """Camera, stage and light of one head, with one hardware lock and an emergency stop.

    Parameters
    ----------
    config
        The validated configuration (kept for optics, limits and calibration).
    camera, stage, light
        Open or unopened devices; :meth:`open` opens them.
    simulator
        The simulated world behind simulated backends (ground truth for tests), or ``None`` on real hardware.
    """

    def __init__(
        self,
        config: InstrumentConfig,
        camera: Camera,
        stage: Stage,
        light: Light,
        simulator: object | None = None,
    ) -> None:
        self.config = config
        self.camera = camera
        self.stage = stage
        self.light = light
        self.simulator = simulator
        self._lock = threading.Lock()
        self._owner: str | None = None
        self._estop = threading.Event()
        self._estop_reason = ""

    @classmethod
    def from_config(cls, config: InstrumentConfig) -> "Instrument":
        """Build the devices the configuration names (not yet opened)."""
        stage = _make_stage(config)
        light = _make_light(config)
        simulator = None
        if config.camera.backend == "genicam":
            from drivers.camera.genicam import GenicamCamera

            camera: Camera = GenicamCamera(config.camera.cti, device=config.camera.device,
                                           timeout_s=config.camera.timeout_s)
        else:
            from drivers.camera.simulated import SimulatedCamera
            from drivers.sim import world_from_config

            simulator = world_from_config(config.optics, config.simulator)
            camera = SimulatedCamera(simulator, z_source=stage.position_um, illumination=_illumination_of(light),
                                     timeout_s=config.camera.timeout_s)
        return cls(config, camera, stage, light, simulator)

    # -- lifecycle -------------------------------------------------------------------------------------------
    def open(self) -> None:
        """Open all devices and apply the configured camera settings and stage velocity."""
        self.stage.open()
        self.light.open()
        self.camera.open()
        self.apply_camera_config()
        if self.config.stage.velocity_um_s is not None:
            self.stage.set_velocity_um_s(self.config.stage.velocity_um_s)

    def apply_camera_config(self) -> None:
        """Apply the configured exposure, gain and pixel format (settings left ``None`` stay as the camera has them)."""
        cam = self.config.camera
        self.camera.configure(exposure_us=cam.exposure_us, gain_db=cam.gain_db, pixel_format=cam.pixel_format)

    def close(self) -> None:
        """Leave the hardware safe (light off, stage stopped) and disconnect; best effort on every device."""
        self._safe_state()
        for device in (self.camera, self.light, self.stage):
            try:
                device.close()
            except DeviceError:
                pass

    def __enter__(self) -> "Instrument":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- ownership -------------------------------------------------------------------------------------------
    @contextmanager
    def session(self, owner: str, timeout_s: float = 0.0, *, safe_on_exit: bool = True) -> Iterator["Instrument"]:
        """Hold the hardware for ``owner`` (a job id, ``"cli"``).

        Raises :class:`InstrumentBusy` naming the current owner if the lock is not free within ``timeout_s``, and
        :class:`EmergencyStopped` while the emergency stop is latched. On exit, normal or not, the light is
        switched off and the stage stopped, so a failed job leaves the head safe. ``safe_on_exit=False`` is for
        short operator actions (set the light, take a live-view frame) whose effect must outlast the session.
        """
        self.check_not_stopped()
        with self._held(owner, timeout_s):
            try:
                # A device still lost fails at its first use in the session, with the attempt's reason.
                self._revive(wait_for_backoff=False)
                yield self
            finally:
                if safe_on_exit:
                    self._safe_state()

    @contextmanager
    def _held(self, owner: str, timeout_s: float) -> Iterator[None]:
        acquired = self._lock.acquire(timeout=timeout_s) if timeout_s > 0 else self._lock.acquire(blocking=False)
        if not acquired:
            raise InstrumentBusy(f"the hardware is in use by {self._owner}", device="instrument")
        self._owner = owner
        try:
            yield
        finally:
            self._owner = None
            self._lock.release()

    @property
    def owner(self) -> str | None:
        return self._owner

    # -- emergency stop --------------------------------------------------------------------------------------
    def emergency_stop(self, reason: str = "emergency stop") -> None:
        """Stop the stage, switch the light off and abort acquisition, from any thread and any state.

        The stop latches: a running job sees :class:`EmergencyStopped` at its next :meth:`check_not_stopped`,
        and no new session starts until :meth:`reset`.
        """
        self._estop_reason = reason
        self._estop.set()
        self._safe_state()

    def reset(self) -> None:
        """Release the emergency-stop latch."""
        self._estop.clear()
        self._estop_reason = ""

    def check_not_stopped(self) -> None:
        """Raise :class:`EmergencyStopped` if the emergency stop is latched; jobs call this between steps."""
        if self._estop.is_set():
            raise EmergencyStopped(self._estop_reason or "emergency stop", device="instrument")

    @property
    def emergency_stopped(self) -> bool:
        return self._estop.is_set()

    @property
    def emergency_reason(self) -> str:
        """Why the emergency stop was pressed; empty while it is not latched."""
        return self._estop_reason

    def _safe_state(self) -> None:
        # Each device separately: a dead camera must not keep the stage moving or the light on. A lost link is not
        # reconnected here (a connection attempt may take seconds): its device raises at once.
        for action in (self.stage.stop, self.light.off, self.camera.stop):
            try:
                action()
            except DeviceError:
                pass

    # -- lost links ------------------------------------------------------------------------------------------
    def _revive(self, *, wait_for_backoff: bool) -> dict[str, ConnectionLost]:
        """Reconnect the devices whose link is lost; the failures, by device."""
        failed: dict[str, ConnectionLost] = {}
        for name, device in (("stage", self.stage), ("light", self.light), ("camera", self.camera)):
            if device.connection().lost_since is not None:
                try:
                    device.reconnect(wait_for_backoff=wait_for_backoff)
                except ConnectionLost as exc:
                    failed[name] = exc
        return failed

    def reconnect(self, owner: str, timeout_s: float = 0.0) -> dict[str, ConnectionLost]:
        """Reconnect every device whose link was lost, now (the operator's action; no back-off), holding the
        hardware for ``owner`` as :meth:`session` does (:class:`InstrumentBusy` while a job holds it: a link lost
        during a job is not restored under it). Also while the stop is latched: nothing moves. Returns the
        devices that are still lost, with why."""
        with self._held(owner, timeout_s):
            return self._revive(wait_for_backoff=False)

    # -- status ----------------------------------------------------------------------------------------------
    def status(self) -> InstrumentStatus:
        """A snapshot of every device; a device that does not answer is reported unhealthy, not raised."""
        health: dict[str, DeviceHealth] = {}

        # Reading the status is the routine use that finds a controller back, at the back-off's pace; not while a
        # session runs, which must not carry on with a controller that may have been restarted under it.
        if self._owner is None:
            self._revive(wait_for_backoff=True)

        def probe(name: str, read: Callable[[], dict], link: Callable[[], LinkState]) -> dict | None:
            try:
                value = read()
            except DeviceError as exc:
                state = link()  # after the read, which may just have lost it
                health[name] = DeviceHealth(False, str(exc), connected=state.connected, lost_since=state.lost_since,
                                            reconnect_attempts=state.attempts, retry_in_s=round(state.retry_in_s, 2))
                return None
            health[name] = DeviceHealth(True)
            return value

        stage = probe("stage", lambda: asdict(self.stage.status()), self.stage.connection)
        light = probe("light", lambda: {ch: asdict(st) for ch, st in self.light.state().items()},
                      self.light.connection)
        camera = probe("camera", lambda: {"info": asdict(self.camera.info()),
                                          "settings": asdict(self.camera.settings()),
                                          "acquiring": self.camera.is_acquiring()}, self.camera.connection)
        return InstrumentStatus(
            name=self.config.name,
            owner=self._owner,
            emergency_stopped=self.emergency_stopped,
            emergency_reason=self.emergency_reason,
            stage=stage,
            light=light,
            camera=camera,
            health=health,
        )

    def start_move(self, z_um: float) -> MoveStatus:
        """Start an absolute stage move to ``z_um``; returns its :class:`MoveStatus` (``.wait()`` to arrive)."""
        distance_um = abs(z_um - self.stage.position_um())
        self.stage.move_to(z_um)
        return MoveStatus(self.stage, z_um, self.config.stage.timeout_s + 2.0 * distance_um / self.stage.velocity_um_s())

    def settle(self) -> None:
        """Wait the configured extra settle time after the stage reports on target."""
        if self.config.stage.settle_s > 0:
            time.sleep(self.config.stage.settle_s)


def _make_stage(config: InstrumentConfig) -> Stage:
    if config.stage.backend == "gcs":
        from drivers.stage.gcs import GcsStage

        return GcsStage(config.stage.port, baudrate=config.stage.baudrate, timeout_s=config.stage.timeout_s,
                        min_um=config.stage.min_um, max_um=config.stage.max_um)
    from drivers.stage.simulated import SimulatedStage

    return SimulatedStage(min_um=config.stage.min_um, max_um=config.stage.max_um)


def _make_light(config: InstrumentConfig) -> Light:
    if config.light.backend == "pe":
        from drivers.light.pe import PeLight

        return PeLight(config.light.port, baudrate=config.light.baudrate, timeout_s=config.light.timeout_s)
    from drivers.light.simulated import SimulatedLight

    return SimulatedLight()


def _illumination_of(light: Light) -> Callable[[], float]:
    """What the simulated camera sees of the light: the sum over lit channels of intensity/100.

    The simulated light models the LEDs' rise time itself; for a real controller the set values are all we know.
    """
    model_output = getattr(light, "illumination", None)
    if callable(model_output):
        return model_output

    def from_state() -> float:
        return sum(st.intensity_pct / 100.0 for st in light.state().values() if st.on)

    return from_state
