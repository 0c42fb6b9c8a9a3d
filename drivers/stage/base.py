"""The Z-stage protocol, in micrometres.

Motion commands return as soon as the controller has accepted them; :meth:`Stage.wait_on_target` blocks (with a
timeout) until the axis has arrived and settled. That split lets a Z-sweep overlap processing with motion and lets
an emergency stop interrupt a move from another thread.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

from drivers.serial_link import Reconnectable


@dataclass(frozen=True)
class StageStatus:
    """A snapshot of the axis, as the status endpoint and the CLI report it."""

    position_um: float
    target_um: float
    on_target: bool
    moving: bool
    referenced: bool
    servo_on: bool
    velocity_um_s: float
    travel_um: tuple[float, float]


class Stage(Reconnectable, abc.ABC):
    """One motorized axis.

    Implementations: :class:`drivers.stage.gcs.GcsStage` (serial, PI GCS subset) and
    :class:`drivers.stage.simulated.SimulatedStage` (in-process). All methods raise
    :class:`drivers.errors.DeviceError` subclasses on failure; none blocks longer than its timeout.
    """

    @abc.abstractmethod
    def open(self) -> None:
        """Connect. Idempotent."""

    @abc.abstractmethod
    def close(self) -> None:
        """Disconnect. Does not move the axis. Idempotent."""

    def __enter__(self) -> "Stage":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @abc.abstractmethod
    def identify(self) -> str:
        """The controller's identification string (vendor, model, serial, firmware)."""

    @abc.abstractmethod
    def home(self, timeout_s: float = 60.0) -> None:
        """Switch the servo on, run the reference move and wait until the axis is referenced."""

    @abc.abstractmethod
    def is_referenced(self) -> bool: ...

    @abc.abstractmethod
    def move_to(self, z_um: float) -> None:
        """Start an absolute move. Raises ``ValueError`` for a target outside :meth:`travel_um`."""

    @abc.abstractmethod
    def move_by(self, dz_um: float) -> None:
        """Start a relative move."""

    @abc.abstractmethod
    def wait_on_target(self, timeout_s: float) -> None:
        """Block until the axis is on target and settled; raise :class:`~drivers.errors.DeviceTimeout` otherwise."""

    @abc.abstractmethod
    def position_um(self) -> float:
        """Measured position (carries servo jitter when on target)."""

    @abc.abstractmethod
    def target_um(self) -> float:
        """Commanded target."""

    @abc.abstractmethod
    def on_target(self) -> bool: ...

    @abc.abstractmethod
    def is_moving(self) -> bool: ...

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop at once where the axis is. Safe to call in any state, from any thread; never raises for
        'controller stopped by command' (that is what was asked)."""

    @abc.abstractmethod
    def travel_um(self) -> tuple[float, float]:
        """Soft travel limits (min, max)."""

    @abc.abstractmethod
    def velocity_um_s(self) -> float: ...

    @abc.abstractmethod
    def set_velocity_um_s(self, velocity_um_s: float) -> None: ...

    def move_and_wait(self, z_um: float, timeout_s: float) -> None:
        """Absolute move, then wait until settled."""
        self.move_to(z_um)
        self.wait_on_target(timeout_s)

    def status(self) -> StageStatus:
        return StageStatus(
            position_um=self.position_um(),
            target_um=self.target_um(),
            on_target=self.on_target(),
            moving=self.is_moving(),
            referenced=self.is_referenced(),
            servo_on=self.servo_on(),
            velocity_um_s=self.velocity_um_s(),
            travel_um=self.travel_um(),
        )

    @abc.abstractmethod
    def servo_on(self) -> bool: ...
