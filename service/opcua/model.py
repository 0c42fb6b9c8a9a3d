"""What the OPC 40100-1 model shows of the service: the state machines' states and a job's result state.

Kept apart from the server so the mapping reads as one table and is tested without a socket.
"""

from __future__ import annotations

from dataclasses import dataclass

MV_NAMESPACE = "http://opcfoundation.org/UA/MachineVision"

# NodeIds (in the Machine Vision namespace) of the type nodes the server uses, from the official NodeSet2.
VISION_SYSTEM_TYPE = 1003
RESULT_READY_EVENT_TYPE = 1024
JOB_STARTED_EVENT_TYPE = 1013
READY_EVENT_TYPE = 1023
DIAGNOSTIC_INFO_EVENT_TYPE = 1037
DATA_TYPES = {"RecipeIdExternalDataType": 3002, "RecipeIdInternalDataType": 3013, "ConfigurationIdDataType": 3008}
STATE_IDS = {"Preoperational": 5028, "Halted": 5029, "Error": 5030, "Operational": 5031,
             "Initialized": 5056, "Ready": 5057, "SingleExecution": 5058, "ContinuousExecution": 5059}
"""The state objects of VisionStateMachineType and VisionAutomaticModeStateMachineType: a CurrentState's Id."""

DEVICES = ("camera", "stage", "light")
"""The devices whose faults put the head in Error (:class:`drivers.errors.DeviceError` names them)."""

RESULT_STATES = {"succeeded": 1, "cancelled": 3, "interrupted": 3, "failed": 4}
"""ResultStateDataType (OPC 40100-1, 12.19) of a finished job: 1 completed, 3 aborted, 4 failed. A program whose
verdict is nok completed: its verdict is in the result's content."""


@dataclass(frozen=True)
class HeadState:
    """What the state machines follow.

    ``started``: the instrument is open and the server serves; ``halted``: the emergency stop is latched (the HTTP
    stop, an OPC UA Halt); ``fault``: a device fault (a hardware job failed on a device since the last Reset, or a
    device has not answered the last status reads); ``executing``: a job of the hardware lane is queued or
    running.
    """

    started: bool
    halted: bool
    fault: str | None
    executing: bool


def vision_states(head: HeadState) -> tuple[str, str | None]:
    """The VisionStateMachine's state and the AutomaticModeStateMachine's (``None`` outside Operational).

    Halted wins over Error (the head is stopped and dark either way; the stop must be released first); Initialized
    is passed through at once, since a program needs no preparation (every stored program is a prepared recipe).
    """
    if not head.started:
        return "Preoperational", None
    if head.halted:
        return "Halted", None
    if head.fault is not None:
        return "Error", None
    return "Operational", "SingleExecution" if head.executing else "Ready"


def device_fault(job_state: str, lane: str | None, error: str | None) -> str | None:
    """The fault a finished job reports, if it is one: a hardware job that failed on a device (its error starts
    with the device's name, as :func:`service.kinds.common.device_failure` writes a
    :class:`~drivers.errors.DeviceError`)."""
    if job_state != "failed" or lane != "hardware" or not error:
        return None
    return error if error.split(":", 1)[0] in DEVICES else None
