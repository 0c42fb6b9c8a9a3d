"""Physics of the Z-axis: the one model behind the serial emulator and the in-process simulated stage.

Everything is computed from the clock when asked (no background thread): a move is a straight segment at the set
velocity from where the axis was when it was commanded, followed by a settle time after which the axis is on
target; on target, the measured position carries servo jitter. Units are those of the controller (mm, mm/s, s),
so the emulator prints them unchanged and the simulated stage converts at its door, like the serial driver.
"""

from __future__ import annotations

import math
import random
import threading
import time
from dataclasses import dataclass
from typing import Callable

# GCS error codes the model can raise (see shared/spec/zstage-gcs.md).
PARAMETER_ERROR = 1
NOT_READY_TO_MOVE = 5
OUT_OF_LIMITS = 7
STOPPED = 10
UNKNOWN_COMMAND = 2
MEANING = {
    PARAMETER_ERROR: "parameter syntax error",
    UNKNOWN_COMMAND: "unknown command",
    NOT_READY_TO_MOVE: "move attempted while servo is off or the axis is not referenced",
    OUT_OF_LIMITS: "position out of limits",
    STOPPED: "controller was stopped by command",
}


class StageFault(Exception):
    """The controller refuses a request; ``code`` is the GCS error code it reports."""

    def __init__(self, code: int, message: str) -> None:
        self.code = code
        super().__init__(message)


@dataclass(frozen=True)
class StageParams:
    """Mechanics of one axis; defaults are those of the spec's controller."""

    min_mm: float = -12.5
    max_mm: float = 12.5
    velocity_mm_s: float = 1.0
    max_velocity_mm_s: float = 10.0
    settle_s: float = 0.020
    jitter_rms_mm: float = 20e-6
    # Where the mechanics are at power-up; unknown to the controller (it reports 0) until referenced.
    power_up_mm: float = 1.0
    reference_mm: float = 0.0

    def __post_init__(self) -> None:
        for name in ("min_mm", "max_mm", "velocity_mm_s", "max_velocity_mm_s", "settle_s", "jitter_rms_mm",
                     "power_up_mm", "reference_mm"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"StageParams.{name} must be finite, got {getattr(self, name)!r}")
        if self.min_mm >= self.max_mm:
            raise ValueError(f"StageParams.min_mm ({self.min_mm}) must be below max_mm ({self.max_mm})")
        if not 0 < self.velocity_mm_s <= self.max_velocity_mm_s:
            raise ValueError(f"StageParams.velocity_mm_s must be in (0, {self.max_velocity_mm_s}], "
                             f"got {self.velocity_mm_s}")
        if self.settle_s < 0 or self.jitter_rms_mm < 0:
            raise ValueError("StageParams.settle_s and jitter_rms_mm must not be negative")
        if not self.min_mm <= self.reference_mm <= self.max_mm:
            raise ValueError(f"StageParams.reference_mm ({self.reference_mm}) must lie within min_mm..max_mm")


class StageModel:
    """One servo axis: servo state, referencing, limits, velocity, travel, settle and jitter. Thread-safe.

    Parameters
    ----------
    params
        The axis' mechanics.
    clock
        Monotonic time in seconds; tests pass a fake clock to step time exactly.
    seed
        Seed of the servo-jitter noise.
    """

    def __init__(self, params: StageParams | None = None, *, clock: Callable[[], float] = time.monotonic,
                 seed: int | None = None) -> None:
        self.params = params or StageParams()
        self._clock = clock
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._servo = False
        self._referenced = False
        self._referencing = False
        self._velocity = self.params.velocity_mm_s
        # The segment being travelled: from _start at _t0 to _target, arriving at _t_arrive.
        self._start = self.params.power_up_mm
        self._target = self.params.power_up_mm
        self._t0 = clock()
        self._t_arrive = self._t0 - self.params.settle_s
        # Physical coordinates are those the controller uses once referenced; until then it counts from where it
        # was switched on, which it reports as 0.
        self._offset = self.params.power_up_mm

    # -- internal, under the lock ----------------------------------------------------------------------------
    def _physical(self, now: float) -> float:
        if now >= self._t_arrive:
            return self._target
        fraction = (now - self._t0) / (self._t_arrive - self._t0)
        return self._start + fraction * (self._target - self._start)

    def _update(self, now: float) -> None:
        if self._referencing and now >= self._t_arrive:
            self._referencing = False
            self._referenced = True
            self._offset = 0.0

    def _go(self, now: float, target_physical: float) -> None:
        here = self._physical(now)
        self._start, self._target, self._t0 = here, target_physical, now
        self._t_arrive = now + abs(target_physical - here) / self._velocity

    def _freeze(self, now: float) -> None:
        here = self._physical(now)
        self._start = self._target = here
        self._t0 = self._t_arrive = now
        self._referencing = False

    def _check_ready(self, what: str) -> None:
        if not self._servo:
            raise StageFault(NOT_READY_TO_MOVE, f"{what}: servo is off")
        if not self._referenced:
            raise StageFault(NOT_READY_TO_MOVE, f"{what}: axis is not referenced")

    # -- queries ---------------------------------------------------------------------------------------------
    def position_mm(self) -> float:
        """Measured position; with jitter once the axis has arrived under servo control."""
        with self._lock:
            now = self._clock()
            self._update(now)
            position = self._physical(now) - self._offset
            if self._servo and now >= self._t_arrive and self.params.jitter_rms_mm > 0:
                position += self._rng.gauss(0.0, self.params.jitter_rms_mm)
            return position

    def target_mm(self) -> float:
        with self._lock:
            self._update(self._clock())
            return self._target - self._offset

    def on_target(self) -> bool:
        """Arrived and settled."""
        with self._lock:
            now = self._clock()
            self._update(now)
            return now >= self._t_arrive + self.params.settle_s

    def moving(self) -> bool:
        with self._lock:
            now = self._clock()
            self._update(now)
            return now < self._t_arrive

    def referenced(self) -> bool:
        with self._lock:
            self._update(self._clock())
            return self._referenced

    def referencing(self) -> bool:
        with self._lock:
            self._update(self._clock())
            return self._referencing

    def servo(self) -> bool:
        with self._lock:
            return self._servo

    def velocity_mm_s(self) -> float:
        with self._lock:
            return self._velocity

    def limits_mm(self) -> tuple[float, float]:
        return self.params.min_mm, self.params.max_mm

    # -- commands --------------------------------------------------------------------------------------------
    def set_servo(self, on: bool) -> None:
        """Switching the servo off stops the axis where it is (it is no longer driven)."""
        with self._lock:
            now = self._clock()
            self._update(now)
            if not on:
                self._freeze(now)
            self._servo = bool(on)

    def set_velocity(self, velocity_mm_s: float) -> None:
        """Applies to the next move (a move in progress keeps its speed, as on the controller's trajectory)."""
        if not (math.isfinite(velocity_mm_s) and 0 < velocity_mm_s <= self.params.max_velocity_mm_s):
            raise StageFault(PARAMETER_ERROR, f"velocity {velocity_mm_s} outside (0, "
                                              f"{self.params.max_velocity_mm_s}] mm/s")
        with self._lock:
            self._velocity = float(velocity_mm_s)

    def reference(self) -> None:
        """Start the reference move to the reference switch; the axis counts as referenced once there."""
        with self._lock:
            now = self._clock()
            self._update(now)
            if not self._servo:
                raise StageFault(NOT_READY_TO_MOVE, "reference move: servo is off")
            self._referenced = False
            self._referencing = True
            self._go(now, self.params.reference_mm)

    def _move_locked(self, target_mm: float) -> None:
        now = self._clock()
        self._update(now)
        self._check_ready("move")
        if not self.params.min_mm <= target_mm <= self.params.max_mm:
            raise StageFault(OUT_OF_LIMITS, f"target {target_mm:.6f} mm outside {self.params.min_mm}.."
                                            f"{self.params.max_mm} mm")
        self._go(now, target_mm + self._offset)

    def move_to(self, target_mm: float) -> None:
        """Absolute move; retargets a move in progress."""
        if not math.isfinite(target_mm):
            raise StageFault(PARAMETER_ERROR, f"target {target_mm} is not a number")
        with self._lock:
            self._move_locked(target_mm)

    def move_by(self, delta_mm: float) -> None:
        """Relative to the commanded target (GCS ``MVR``), so repeated steps do not accumulate jitter."""
        if not math.isfinite(delta_mm):
            raise StageFault(PARAMETER_ERROR, f"step {delta_mm} is not a number")
        with self._lock:
            self._move_locked(self._target - self._offset + delta_mm)

    def stop(self) -> None:
        """Freeze where the axis is; the target becomes that position; a reference move is abandoned."""
        with self._lock:
            now = self._clock()
            self._update(now)
            self._freeze(now)
