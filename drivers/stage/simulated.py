"""In-process simulated Z-stage: the :class:`~drivers.stage.model.StageModel` behind the :class:`Stage` API.

It behaves like the serial stage on the emulator, timing included (travel at the set velocity, settle, servo
jitter), because both run the same model; only the wire is missing. The embedded default instrument uses it.
"""

from __future__ import annotations

import time
from typing import Callable

from drivers.errors import ControllerError, DeviceTimeout, NotConnected
from drivers.stage.base import Stage
from drivers.stage.checks import check_soft_limits, check_target, check_timeout, check_velocity, require_finite
from drivers.stage.model import MEANING, StageFault, StageModel, StageParams

DEVICE = "stage"
IDN = "omm3d,simulated Z-stage,SIM-0001,1.0.0"


class SimulatedStage(Stage):
    """A simulated axis in micrometres.

    Parameters
    ----------
    min_um, max_um
        Soft travel limits; each one not given is the model's range.
    params
        Mechanics (velocity, settle time, jitter, range); the spec controller's defaults if not given.
    clock
        Monotonic time in seconds, shared with the model; waits sleep in real time, so pass a fake clock only to
        tests that do not wait.
    seed
        Seed of the servo jitter.
    poll_s
        Longest sleep between checks while waiting, so a stop from another thread ends a wait promptly.
    """

    def __init__(self, *, min_um: float | None = None, max_um: float | None = None,
                 params: StageParams | None = None, clock: Callable[[], float] = time.monotonic,
                 seed: int | None = None, poll_s: float = 0.002) -> None:
        low, high = check_soft_limits(min_um, max_um)
        self.model = StageModel(params, clock=clock, seed=seed)
        model_low, model_high = (limit * 1000.0 for limit in self.model.limits_mm())
        self._limits_um = (model_low if low is None else low, model_high if high is None else high)
        if self._limits_um[0] >= self._limits_um[1]:
            raise ValueError(f"stage: travel limits {self._limits_um} are empty (check min_um / max_um)")
        self._clock = clock
        self._poll_s = poll_s
        self._open = False

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    def _model(self, command: str) -> StageModel:
        if not self._open:
            raise NotConnected("simulated stage is not open", device=DEVICE, command=command)
        return self.model

    def _do(self, command: str, action: Callable[[StageModel], None]) -> None:
        try:
            action(self._model(command))
        except StageFault as fault:
            raise ControllerError(MEANING.get(fault.code, str(fault)), code=fault.code, device=DEVICE,
                                  command=command) from None

    def _wait(self, done: Callable[[], bool], deadline: float, message: str, command: str) -> None:
        while not done():
            left = deadline - self._clock()
            if left <= 0:
                raise DeviceTimeout(message, device=DEVICE, command=command)
            time.sleep(min(left, self._poll_s))

    def identify(self) -> str:
        self._model("identify")
        return IDN

    def home(self, timeout_s: float = 60.0) -> None:
        deadline = self._clock() + check_timeout(timeout_s)
        def start(model: StageModel) -> None:
            model.set_servo(True)
            model.reference()

        self._do("home", start)
        model = self.model
        self._wait(lambda: not model.referencing(), deadline,
                   f"reference move not finished within {timeout_s:g} s", "home")
        if not model.referenced():
            raise ControllerError("the reference move ended before the axis was referenced (stopped?)",
                                  device=DEVICE, command="home")
        self.wait_on_target(max(0.0, deadline - self._clock()))

    def is_referenced(self) -> bool:
        return self._model("is_referenced").referenced()

    def servo_on(self) -> bool:
        return self._model("servo_on").servo()

    def move_to(self, z_um: float) -> None:
        z_um = require_finite(z_um, "z_um")
        check_target(z_um, self._limits_um, f"z_um = {z_um:g}")
        self._do(f"move_to({z_um:g})", lambda m: m.move_to(z_um / 1000.0))

    def move_by(self, dz_um: float) -> None:
        dz_um = require_finite(dz_um, "dz_um")
        target_um = self.target_um() + dz_um
        check_target(target_um, self._limits_um, f"dz_um = {dz_um:g} (to {target_um:g} µm)")
        self._do(f"move_by({dz_um:g})", lambda m: m.move_by(dz_um / 1000.0))

    def wait_on_target(self, timeout_s: float) -> None:
        deadline = self._clock() + check_timeout(timeout_s)
        model = self._model("wait_on_target")
        self._wait(model.on_target, deadline, f"axis not on target within {timeout_s:g} s", "wait_on_target")

    def position_um(self) -> float:
        return self._model("position_um").position_mm() * 1000.0

    def target_um(self) -> float:
        return self._model("target_um").target_mm() * 1000.0

    def on_target(self) -> bool:
        return self._model("on_target").on_target()

    def is_moving(self) -> bool:
        return self._model("is_moving").moving()

    def stop(self) -> None:
        self._model("stop").stop()

    def travel_um(self) -> tuple[float, float]:
        return self._limits_um

    def velocity_um_s(self) -> float:
        return self._model("velocity_um_s").velocity_mm_s() * 1000.0

    def set_velocity_um_s(self, velocity_um_s: float) -> None:
        velocity_um_s = check_velocity(velocity_um_s)
        self._do(f"set_velocity_um_s({velocity_um_s:g})", lambda m: m.set_velocity(velocity_um_s / 1000.0))
