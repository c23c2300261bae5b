"""What crosses the servo loop's boundary: the samples it sent, its events, its faults and refusals.

Every type here pickles, so the servo process sends them over its pipe unchanged.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ServoSample:
    """One tick as it went out: `q` measured after the send, `qd` the commanded stream's velocity, `q_cmd` sent."""

    t: float
    q: FloatArray
    qd: FloatArray
    q_cmd: FloatArray

    def to_json(self) -> dict[str, Any]:
        return {"t": self.t, "q": self.q.tolist(), "qd": self.qd.tolist(), "q_cmd": self.q_cmd.tolist()}


class FaultReason(enum.StrEnum):
    NO_REPLY = "no_reply"  # more than servo.max_missed_replies late replies in a row
    CONNECTION_LOST = "connection_lost"
    CALL_REFUSED = "call_refused"  # a negative return code or a JSON-RPC error
    PROTOCOL_ERROR = "protocol_error"  # a malformed reply
    SAFETY_MODE = "safety_mode"  # safety left Normal / ReducedMode
    ROBOT_MODE = "robot_mode"  # the robot left Running
    LIMITER = "limiter"  # ruckig refused a sample (a bug upstream)
    INTERNAL_ERROR = "internal_error"  # an unexpected exception in a tick (a bug): the arm is stopped


class ServoFault(Exception):
    """Why the stream stopped; also the exception of the futures it ended."""

    def __init__(self, reason: FaultReason, detail: str, t: float) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail
        self.t = t

    def __reduce__(self) -> tuple[type[ServoFault], tuple[FaultReason, str, float]]:
        return ServoFault, (self.reason, self.detail, self.t)  # across the servo process's pipe


class ServoStateError(RuntimeError):
    """A command that does not fit the loop's state (execute while not armed, a trajectory far from the arm)."""


@dataclass(frozen=True)
class Armed:
    t: float
    q: FloatArray


@dataclass(frozen=True)
class PhaseEntered:
    """The first sample of a new phase label has been sent (e.g. close the cutter at the first `cut`)."""

    motion_id: int
    phase: str
    index: int
    t: float


@dataclass(frozen=True)
class MotionFinished:
    motion_id: int
    t: float
    completed: bool  # False when held or disarmed before its last sample
    samples_sent: int


@dataclass(frozen=True)
class ArmStopped:
    """After a fault: stopJoint was acknowledged and servo mode left."""

    t: float


@dataclass(frozen=True)
class Disarmed:
    t: float


ServoEvent = Armed | PhaseEntered | MotionFinished | ServoFault | ArmStopped | Disarmed
