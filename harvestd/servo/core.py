"""The servo tick's decisions without I/O: the target to send, what its replies mean, when to stop the arm.

Each tick `ServoLoop` asks `step(now)` what to do, sends it, and hands the replies to `receive`; the
core holds the stream's state (armed, the motion, the brake, the fault), so tests drive it with made-up replies.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from harvestd.control.limiter import JointLimiter, JointLimits, LimiterError
from harvestd.drivers.aubo_sync import Outcome
from harvestd.drivers.aubo_types import (
    AuboCallError,
    AuboConnectionError,
    AuboError,
    AuboTimeoutError,
    QueueFullWarning,
    RobotMode,
    RpcError,
    SafetyMode,
)
from harvestd.servo.messages import (
    Armed,
    Disarmed,
    FaultReason,
    MotionFinished,
    PhaseEntered,
    ServoFault,
    ServoSample,
    ServoStateError,
)
from harvestd.servo.settings import ServoSettings
from harvestd.servo.trajectory import StreamTrajectory

FloatArray = NDArray[np.float64]

START_TOLERANCE_RAD = 0.02  # a trajectory must start this close to where the stream is

_Events = tuple[PhaseEntered | MotionFinished, ...]


class ServoState(enum.Enum):
    DISARMED = "disarmed"
    ARMED = "armed"
    FAULTED = "faulted"


@dataclass(frozen=True, eq=False)
class Tick:
    """What to do at this deadline: send `target` (with the mode queries when `poll`), retry the stop, or nothing.

    `fault` is set when the limiter refused the sample: the stream has stopped and nothing is to be sent.
    """

    target: FloatArray | None = None
    poll: bool = False
    stop: bool = False
    fault: ServoFault | None = None


@dataclass(frozen=True)
class Reading:
    """The replies to one tick's batch as the driver returned them; `sent` is when the batch went out."""

    sent: float
    servo: Outcome[int]
    joints: Outcome[FloatArray]
    modes: tuple[Outcome[SafetyMode], Outcome[RobotMode]] | None = None  # when the tick polled


@dataclass(frozen=True, eq=False)
class Decision:
    """What a tick's replies mean: in this order, stop the arm on `fault`, offer `sample`, emit `events`,
    answer the motion's future with `finished` and, on `at_rest`, the hold and disarm waiting for rest."""

    reply_s: float | None = None  # from the send to servoJoint's reply; None when missed or refused
    late_replies: int = 0  # replies later than servo.reply_timeout_s in this tick
    fault: ServoFault | None = None
    sample: ServoSample | None = None
    events: _Events = ()
    finished: MotionFinished | None = None
    at_rest: bool = False


@dataclass
class _Motion:
    motion_id: int
    trajectory: StreamTrajectory
    index: int = 0
    phase: str | None = None


class ServoCore:
    """The stream's state and every decision of a tick; the caller does the I/O and the futures."""

    def __init__(self, limits: JointLimits, settings: ServoSettings) -> None:
        self.settings = settings
        self._limits = limits
        self.state = ServoState.DISARMED
        self.fault: ServoFault | None = None  # the last fault, until the next arm
        self.stop_pending = False  # faulted, and stopJoint not yet acknowledged
        self._limiter: JointLimiter | None = None
        self._motion: _Motion | None = None
        self._braking = False
        self._target = np.zeros(6)
        self._q_measured = np.zeros(6)
        self._missed_replies = 0
        self._next_poll = 0.0
        self._next_stop_attempt = 0.0
        self._stop_backoff = settings.reconnect_backoff_min_s

    @property
    def armed(self) -> bool:
        return self.state is ServoState.ARMED

    @property
    def q(self) -> FloatArray:
        """Where the stream is: the limiter's last output."""
        assert self._limiter is not None
        return self._limiter.q

    @property
    def moving(self) -> bool:
        """Streaming a motion, braking, or not yet at rest: leaving the stream then needs a stopJoint."""
        return self._motion is not None or self._braking or self._limiter is None or not self._limiter.at_rest

    # --- commands ------------------------------------------------------------------------------------------

    def arm(self, now: float, q: FloatArray) -> Armed:
        """The controller is in servo mode at `q`: hold there from the next tick."""
        self._limiter = JointLimiter(self._limits, self.settings.period_s, q)
        self._q_measured = q
        self.state = ServoState.ARMED
        self.fault = None
        self._braking = False
        self._missed_replies = 0
        self._next_poll = now + 1.0 / self.settings.state_poll_hz
        return Armed(now, q.copy())

    def execute(self, motion_id: int, trajectory: StreamTrajectory) -> None:
        """Stream `trajectory` from the next tick; refused unless armed, idle and starting where the stream is."""
        if self.state is not ServoState.ARMED:
            raise ServoStateError(f"cannot stream a trajectory: the servo loop is {self.state.value}")
        if self._motion is not None or self._braking:
            raise ServoStateError("cannot stream a trajectory: another motion is active")
        offset = float(np.max(np.abs(trajectory.q[0] - self.q)))
        if offset > START_TOLERANCE_RAD:
            raise ServoStateError(
                f"the trajectory starts {np.degrees(offset):.1f} degrees from the arm (at most "
                f"{np.degrees(START_TOLERANCE_RAD):.1f})"
            )
        self._motion = _Motion(motion_id, trajectory)

    def hold(self, now: float) -> MotionFinished | None:
        """Abandon the motion (returned, if any) and brake; `receive` says `at_rest` once the brake is done."""
        if self.state is not ServoState.ARMED:
            raise ServoStateError(f"cannot hold: the servo loop is {self.state.value}")
        finished = self._end_motion(completed=False, now=now)
        self._braking = True
        return finished

    def disarmed(self, now: float) -> Disarmed:
        """Servo mode was left at rest."""
        self.state = ServoState.DISARMED
        return Disarmed(now)

    def enter_fault(self, fault: ServoFault) -> bool:
        """Stop streaming now and owe a stopJoint; False when already faulted (the first fault stands)."""
        if self.state is ServoState.FAULTED:
            return False
        self.state = ServoState.FAULTED
        self.fault = fault
        self._braking = False
        self._motion = None
        self.stop_pending = True
        self._stop_backoff = self.settings.reconnect_backoff_min_s
        return True

    def stop_failed(self, now: float) -> None:
        """The stop did not get through: try again after a pause that doubles up to the reconnect maximum."""
        self._next_stop_attempt = now + self._stop_backoff
        self._stop_backoff = min(2.0 * self._stop_backoff, self.settings.reconnect_backoff_max_s)

    def stop_acknowledged(self) -> None:
        self.stop_pending = False

    def close(self) -> None:
        """The loop is ending: nothing streams any more."""
        self.state = ServoState.DISARMED
        self._motion = None

    # --- the tick ------------------------------------------------------------------------------------------

    def step(self, now: float) -> Tick:
        """This tick's decision: armed, the next sample through the limiter; faulted, whether a stop is due."""
        if self.state is ServoState.ARMED:
            assert self._limiter is not None
            try:
                self._target = self._next_target(self._limiter)
            except LimiterError as exc:
                fault = ServoFault(FaultReason.LIMITER, str(exc), now)
                self.enter_fault(fault)
                return Tick(fault=fault)
            return Tick(target=self._target, poll=now >= self._next_poll)
        if self.stop_pending and now >= self._next_stop_attempt:
            return Tick(stop=True)
        return Tick()

    def receive(self, reading: Reading, now: float) -> Decision:
        """Judge the replies to the target `step` gave, in the order they were asked; `now` dates a finished motion."""
        assert self._limiter is not None
        sent = reading.sent
        late, fault, reply = self._servo_reply(reading.servo, sent)
        if self.state is not ServoState.ARMED:
            return Decision(None, late, fault)
        if reply is not None:
            more, fault = self._read_back(reading, sent)
            late += more
        sample = ServoSample(sent, self._q_measured.copy(), self._limiter.qd, self._target)
        if self.state is not ServoState.ARMED:
            return Decision(reply, late, fault, sample)
        events, finished, at_rest = self._after_send(sent, now)
        return Decision(reply, late, None, sample, events, finished, at_rest)

    def _next_target(self, limiter: JointLimiter) -> FloatArray:
        motion = self._motion
        if motion is not None:
            i = motion.index
            trajectory = motion.trajectory
            return limiter.step_track(trajectory.q[i], trajectory.qd[i], trajectory.qdd[i])
        if self._braking:
            return limiter.step_stop()
        return limiter.step_track(limiter.q)

    def _servo_reply(self, outcome: Outcome[int], sent: float) -> tuple[int, ServoFault | None, float | None]:
        """Late replies, a fault, and servoJoint's reply time (None when it was missed or refused)."""
        try:
            outcome.result()
        except AuboTimeoutError as exc:  # the target went out and will most likely act: the stream moves on
            return 1, self._missed_reply(exc, sent), None
        except QueueFullWarning:
            return 0, None, _reply_time(outcome, sent)  # not taken; the next tick's target supersedes it
        except AuboError as exc:
            return 0, self._fault(fault_for(exc, sent)), None
        self._missed_replies = 0
        return 0, None, _reply_time(outcome, sent)

    def _read_back(self, reading: Reading, sent: float) -> tuple[int, ServoFault | None]:
        """Measured joints for the sample, then the mode poll when there was one: both asked after the target."""
        try:
            self._q_measured = reading.joints.result()
        except AuboTimeoutError as exc:
            return 1, self._missed_reply(exc, sent)
        except AuboError as exc:
            return 0, self._fault(fault_for(exc, sent))
        if reading.modes is None:
            return 0, None
        self._next_poll = sent + 1.0 / self.settings.state_poll_hz
        safety_outcome, robot_outcome = reading.modes
        try:
            safety = safety_outcome.result()
            if not safety.allows_motion:
                return 0, self._fault(ServoFault(FaultReason.SAFETY_MODE, f"safety mode is {safety.value}", sent))
            robot = robot_outcome.result()
            if robot is not RobotMode.RUNNING:
                return 0, self._fault(ServoFault(FaultReason.ROBOT_MODE, f"robot mode is {robot.value}", sent))
        except AuboTimeoutError as exc:
            return 1, self._missed_reply(exc, sent)
        except AuboError as exc:
            return 0, self._fault(fault_for(exc, sent))
        return 0, None

    def _missed_reply(self, exc: AuboTimeoutError, now: float) -> ServoFault | None:
        self._missed_replies += 1
        if self._missed_replies <= self.settings.max_missed_replies:
            return None
        detail = f"{self._missed_replies} replies in a row later than {self.settings.reply_timeout_s * 1000:.0f} ms"
        return self._fault(ServoFault(FaultReason.NO_REPLY, f"{detail} ({exc.method})", now))

    def _fault(self, fault: ServoFault) -> ServoFault | None:
        return fault if self.enter_fault(fault) else None

    def _after_send(self, sent: float, now: float) -> tuple[_Events, MotionFinished | None, bool]:
        """Events of the sample just sent: a new phase, the end of a motion, rest after a brake."""
        assert self._limiter is not None
        motion = self._motion
        if motion is not None:
            events: list[PhaseEntered | MotionFinished] = []
            label = motion.trajectory.phase[motion.index]
            if label != motion.phase:
                motion.phase = label
                events.append(PhaseEntered(motion.motion_id, label, motion.index, sent))
            motion.index += 1
            if motion.index < len(motion.trajectory):
                return tuple(events), None, False
            finished = MotionFinished(motion.motion_id, now, True, motion.index)
            self._motion = None
            return (*events, finished), finished, False
        if self._braking and self._limiter.at_rest:
            self._braking = False
            return (), None, True
        return (), None, False

    def _end_motion(self, completed: bool, now: float) -> MotionFinished | None:
        motion, self._motion = self._motion, None
        if motion is None:
            return None
        return MotionFinished(motion.motion_id, now, completed, motion.index)


def arming_refusal(robot: RobotMode, safety: SafetyMode, now: float) -> ServoFault | None:
    """Why the arm may not enter servo mode in these modes (None: it may)."""
    if robot is not RobotMode.RUNNING:
        return ServoFault(FaultReason.ROBOT_MODE, f"cannot arm: robot mode is {robot.value}", now)
    if not safety.allows_motion:
        return ServoFault(FaultReason.SAFETY_MODE, f"cannot arm: safety mode is {safety.value}", now)
    return None


def fault_for(exc: AuboError, now: float) -> ServoFault:
    """The fault a failed controller call means."""
    if isinstance(exc, AuboTimeoutError):
        return ServoFault(FaultReason.NO_REPLY, str(exc), now)
    if isinstance(exc, AuboConnectionError):
        return ServoFault(FaultReason.CONNECTION_LOST, str(exc), now)
    if isinstance(exc, AuboCallError | RpcError):
        return ServoFault(FaultReason.CALL_REFUSED, str(exc), now)
    return ServoFault(FaultReason.PROTOCOL_ERROR, str(exc), now)


def _reply_time(outcome: Outcome[int], sent: float) -> float | None:
    return None if outcome.replied_at is None else outcome.replied_at - sent
