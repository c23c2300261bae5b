"""The servo tick's decisions, driven on `ServoCore` with made-up replies: no socket, no thread, no clock.

`tests/test_servo_loop.py` runs the same behaviour end to end against the simulated controller.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from harvestd.config import Config
from harvestd.control.limiter import JointLimits
from harvestd.drivers.aubo_sync import Outcome
from harvestd.drivers.aubo_types import (
    AuboCallError,
    AuboConnectionError,
    AuboError,
    AuboProtocolError,
    AuboTimeoutError,
    QueueFullWarning,
    RobotMode,
    RpcError,
    SafetyMode,
)
from harvestd.servo.core import Decision, Reading, ServoCore, ServoState, Tick, arming_refusal, fault_for
from harvestd.servo.messages import FaultReason, MotionFinished, PhaseEntered, ServoFault, ServoStateError
from harvestd.servo.settings import ServoSettings
from harvestd.servo.trajectory import StreamTrajectory

CONFIG = Config()
HOME = np.radians(CONFIG.arm.home_deg)
LIMITS = JointLimits.from_arm_config(CONFIG.arm)
SETTINGS = ServoSettings.from_config(CONFIG)
PERIOD = SETTINGS.period_s
REPLY_S = 0.0007  # every answered call's reply time here
OFFSET = np.array([0.4, -0.3, 0.25, 0.35, -0.4, 0.5])
OK = "ok"
LATE = "late"
Reply = str | AuboError  # OK, LATE or the error the call failed with


class Rig:
    """A core armed at HOME on a made-up clock: each `tick` steps it, replies as told and returns both halves."""

    def __init__(self, settings: ServoSettings = SETTINGS) -> None:
        self.core = ServoCore(LIMITS, settings)
        self.now = 100.0
        self.armed = self.core.arm(self.now, HOME.copy())
        self.polls = 0

    def tick(
        self,
        servo: Reply | Callable[[Tick], Reply] = OK,
        joints: Reply = OK,
        safety: SafetyMode | Reply = SafetyMode.NORMAL,
        robot: RobotMode = RobotMode.RUNNING,
    ) -> tuple[Tick, Decision | None]:
        """One tick: its `Tick`, and the core's `Decision` on the replies when a target went out."""
        self.now += PERIOD
        tick = self.core.step(self.now)
        if tick.target is None:
            return tick, None
        sent = self.now
        if callable(servo):
            servo = servo(tick)
        modes = None
        if tick.poll:
            self.polls += 1
            safety_reply = (OK, safety) if isinstance(safety, SafetyMode) else (safety, None)
            modes = (
                _outcome("getSafetyModeType", *safety_reply, sent),
                _outcome("getRobotModeType", OK, robot, sent),
            )
        reading = Reading(
            sent,
            _outcome("servoJoint", servo, 0, sent),
            _outcome("getJointPositions", joints, tick.target.copy(), sent),
            modes,
        )
        return tick, self.core.receive(reading, sent + REPLY_S)

    def run(self, ticks: int, **replies: Reply) -> list[tuple[Tick, Decision | None]]:
        return [self.tick(**replies) for _ in range(ticks)]


def _outcome(method: str, reply: Reply, value: object, sent: float) -> Outcome[object]:
    if reply == OK:
        return Outcome(method, value, None, sent + REPLY_S)
    if reply == LATE:
        return Outcome(method, None, AuboTimeoutError(method, SETTINGS.reply_timeout_s), None)
    assert isinstance(reply, AuboError)
    return Outcome(method, None, reply, sent + REPLY_S)


def minimum_jerk(q0: np.ndarray, q1: np.ndarray, duration: float, phases: dict[str, float]) -> StreamTrajectory:
    """A smooth in-limit stream; `phases` maps a label to the fraction of the duration where it starts."""
    n = round(duration / PERIOD) + 1
    s = np.linspace(0.0, 1.0, n)[:, None]
    q = q0 + (q1 - q0) * (10 * s**3 - 15 * s**4 + 6 * s**5)
    starts = sorted(phases.items(), key=lambda item: item[1])
    labels = [next(label for label, start in reversed(starts) if i / (n - 1) >= start) for i in range(n)]
    return StreamTrajectory.from_samples(q, labels, PERIOD)


def test_arming_holds_where_the_arm_is():
    rig = Rig()

    targets = [tick.target for tick, _ in rig.run(20)]

    assert rig.armed.q.tolist() == HOME.tolist() and rig.core.armed and not rig.core.moving
    np.testing.assert_array_equal(np.array(targets), np.broadcast_to(HOME, (20, 6)))


def test_an_in_limit_stream_goes_out_unchanged_with_its_phases_and_its_end():
    rig = Rig()
    trajectory = minimum_jerk(HOME, HOME + OFFSET, 1.2, {"approach": 0.0, "cut": 0.5, "retract": 0.8})
    rig.core.execute(7, trajectory)

    ticks = rig.run(len(trajectory) + 5)

    sent = np.array([tick.target for tick, _ in ticks])
    np.testing.assert_allclose(sent[: len(trajectory)], trajectory.q, atol=1e-6)
    np.testing.assert_allclose(sent[len(trajectory) :], np.broadcast_to(sent[len(trajectory) - 1], (5, 6)), atol=1e-9)
    decisions = [decision for _, decision in ticks]
    assert all(d is not None and d.fault is None for d in decisions)
    events = [event for d in decisions if d is not None for event in d.events]
    phases = [(e.phase, e.index) for e in events if isinstance(e, PhaseEntered)]
    assert phases == [
        ("approach", 0),
        ("cut", trajectory.phase.index("cut")),
        ("retract", trajectory.phase.index("retract")),
    ]
    cut = next(e for e in events if isinstance(e, PhaseEntered) and e.phase == "cut")
    assert cut.motion_id == 7 and cut.t == pytest.approx(rig.armed.t + (cut.index + 1) * PERIOD)  # as it went out
    ends = [i for i, d in enumerate(decisions) if d is not None and d.finished is not None]
    assert ends == [len(trajectory) - 1]  # at the last sample, once
    finished = decisions[ends[0]].finished
    assert finished == MotionFinished(7, finished.t, True, len(trajectory)) and events[-1] is finished


def test_each_sample_is_what_went_out_with_the_measured_joints():
    rig = Rig()
    trajectory = minimum_jerk(HOME, HOME + OFFSET, 1.2, {"approach": 0.0})
    rig.core.execute(1, trajectory)
    before = [tick.target for tick, _ in rig.run(10)]

    missed, decision = rig.tick(joints=LATE)  # the read-back is missed: the sample keeps the last measurement
    tick, answered = rig.tick()

    assert decision is not None and decision.sample is not None
    np.testing.assert_array_equal(decision.sample.q_cmd, missed.target)
    np.testing.assert_array_equal(decision.sample.q, before[-1])
    assert answered is not None and answered.sample is not None
    np.testing.assert_array_equal(answered.sample.q_cmd, tick.target)
    np.testing.assert_array_equal(answered.sample.q, tick.target)  # measured == sent in this rig
    np.testing.assert_allclose(answered.sample.qd, trajectory.qd[11], atol=1e-6)  # the commanded stream's
    assert answered.sample.t == rig.now and answered.reply_s == pytest.approx(REPLY_S)


def test_a_trajectory_is_refused_unless_armed_idle_and_starting_at_the_stream():
    trajectory = minimum_jerk(HOME, HOME + OFFSET, 0.2, {"approach": 0.0})
    idle = ServoCore(LIMITS, SETTINGS)
    with pytest.raises(ServoStateError, match="the servo loop is disarmed"):
        idle.execute(1, trajectory)
    rig = Rig()
    with pytest.raises(ServoStateError, match=r"starts 5\.7 degrees from the arm \(at most 1\.1\)"):
        rig.core.execute(1, minimum_jerk(HOME + 0.1, HOME + OFFSET, 0.2, {"approach": 0.0}))
    rig.core.execute(1, minimum_jerk(HOME + 0.019, HOME + OFFSET, 0.2, {"approach": 0.0}))  # within tolerance
    with pytest.raises(ServoStateError, match="another motion is active"):
        rig.core.execute(2, trajectory)
    rig.run(3)
    rig.core.hold(rig.now)
    with pytest.raises(ServoStateError, match="another motion is active"):  # still braking
        rig.core.execute(2, trajectory)


def test_hold_abandons_the_motion_brakes_within_the_limits_and_says_when_at_rest():
    rig = Rig()
    trajectory = minimum_jerk(HOME, HOME + OFFSET, 2.0, {"approach": 0.0})
    rig.core.execute(3, trajectory)
    before = [tick.target for tick, _ in rig.run(60)]

    finished = rig.core.hold(rig.now)

    assert finished == MotionFinished(3, rig.now, False, 60)
    ticks = rig.run(200)
    rest = [i for i, (_, d) in enumerate(ticks) if d is not None and d.at_rest]
    assert len(rest) == 1 and 0 < rest[0] < 150  # braked, once, long before the motion would have ended
    assert not any(d is not None and d.events for _, d in ticks)
    q = np.array([*before[-2:], *(tick.target for tick, _ in ticks)])
    steps = np.diff(q, axis=0)
    assert np.all(steps * steps[0] >= -1e-15)  # a brake: every joint slows to rest, none turns back
    speeds = np.abs(steps) / PERIOD
    assert np.all(speeds <= np.asarray(LIMITS.max_velocity) + 1e-6)
    accelerations = np.abs(np.diff(q, 2, axis=0)) / PERIOD**2
    assert np.all(accelerations <= np.asarray(LIMITS.max_acceleration) * 1.01 + 1e-6)
    held = q[rest[0] + 2]
    np.testing.assert_allclose(q[rest[0] + 2 :], np.broadcast_to(held, (len(q) - rest[0] - 2, 6)), atol=1e-12)
    np.testing.assert_allclose(rig.core.q, held, atol=1e-12)
    assert rig.core.hold(rig.now) is None  # holding again: no motion to end


def test_missed_replies_fault_only_when_more_than_allowed_come_in_a_row():
    rig = Rig()
    late = rig.run(SETTINGS.max_missed_replies, servo=LATE)
    assert all(d is not None and d.fault is None and d.late_replies == 1 and d.reply_s is None for _, d in late)
    assert all(d is not None and d.sample is not None for _, d in late)  # the target went out: the stream goes on
    rig.tick()  # an answer starts the count again
    rig.run(SETTINGS.max_missed_replies, servo=LATE)

    _, decision = rig.tick(servo=LATE)

    assert decision is not None and decision.fault is not None and decision.sample is None
    assert decision.fault.reason is FaultReason.NO_REPLY and decision.fault.t == rig.now
    assert decision.fault.detail == "3 replies in a row later than 24 ms (servoJoint)"
    assert rig.core.state is ServoState.FAULTED and rig.core.fault is decision.fault and rig.core.stop_pending
    assert rig.tick()[0].target is None  # nothing is sent any more


def test_a_queue_full_reply_is_not_a_fault_and_does_not_end_a_run_of_missed_replies():
    rig = Rig()
    rig.run(SETTINGS.max_missed_replies, servo=LATE)

    _, full = rig.tick(servo=QueueFullWarning("rob1.MotionControl.servoJoint", 2))
    _, decision = rig.tick(servo=LATE)

    assert full is not None and full.fault is None and full.reply_s == pytest.approx(REPLY_S)
    assert decision is not None and decision.fault is not None and decision.fault.reason is FaultReason.NO_REPLY


def test_a_missed_read_back_counts_as_a_missed_reply_after_servo_joint_answered():
    rig = Rig()
    rig.run(SETTINGS.max_missed_replies, servo=LATE)
    _, joints = rig.tick(joints=LATE)  # servoJoint's answer started the count again: one missed
    assert joints is not None and joints.fault is None and joints.late_replies == 1 and rig.core.armed

    strict = Rig(replace(SETTINGS, max_missed_replies=0))
    _, decision = strict.tick(joints=LATE)
    assert decision is not None and decision.fault is not None and decision.late_replies == 1
    assert decision.fault.detail == "1 replies in a row later than 24 ms (getJointPositions)"


def test_a_missed_mode_reply_counts_as_a_missed_reply():
    rig = Rig(replace(SETTINGS, max_missed_replies=0))
    ticks = rig.run(20, safety=LATE)
    faults = [(tick.poll, d.fault) for tick, d in ticks if d is not None and d.fault is not None]
    assert len(faults) == 1 and faults[0][0]
    assert faults[0][1].detail == "1 replies in a row later than 24 ms (getSafetyModeType)"


@pytest.mark.parametrize(  # factories: an error raised in a test keeps its frames, so none may outlive it
    ("make_error", "reason"),
    [
        (lambda: AuboCallError("rob1.MotionControl.servoJoint", -13), FaultReason.CALL_REFUSED),
        (lambda: RpcError(-32602, "invalid params", "rob1.MotionControl.servoJoint"), FaultReason.CALL_REFUSED),
        (lambda: AuboConnectionError("the controller closed the connection"), FaultReason.CONNECTION_LOST),
        (lambda: AuboProtocolError("a reply that answers no call"), FaultReason.PROTOCOL_ERROR),
    ],
    ids=["call_refused", "rpc_error", "connection_lost", "protocol_error"],
)
def test_a_refused_call_a_lost_connection_or_a_malformed_reply_faults_at_once(make_error, reason):
    error = make_error()
    rig = Rig()
    rig.core.execute(1, minimum_jerk(HOME, HOME + OFFSET, 1.0, {"approach": 0.0}))
    rig.run(5)

    _, decision = rig.tick(servo=error)

    assert decision is not None and decision.fault is not None and decision.sample is None and not decision.events
    assert decision.fault.reason is reason and decision.fault.detail == str(error) and decision.fault.t == rig.now
    assert rig.core.state is ServoState.FAULTED and rig.core.fault is decision.fault
    assert fault_for(error, 1.0).reason is reason
    with pytest.raises(ServoStateError, match="faulted"):
        rig.core.hold(rig.now)


def test_a_failed_read_back_faults_but_its_sample_went_out():
    rig = Rig()

    _, decision = rig.tick(joints=AuboConnectionError("connection reset"))

    assert decision is not None and decision.fault is not None and decision.fault.reason is FaultReason.CONNECTION_LOST
    assert decision.sample is not None and decision.reply_s == pytest.approx(REPLY_S)


def test_the_modes_are_polled_at_their_rate_and_again_at_once_after_a_missed_servo_reply():
    rig = Rig()
    ticks = rig.run(round(1.0 / PERIOD))  # one second
    polled = [i for i, (tick, _) in enumerate(ticks) if tick.poll]
    every = math.ceil(1.0 / (SETTINGS.state_poll_hz * PERIOD))  # the first tick a poll interval after the last
    assert polled[0] == every - 1 and set(np.diff(polled)) == {every}  # 13 ticks: ~10 Hz, not every tick

    unanswered: list[Tick] = []

    def first_poll_late(tick: Tick) -> Reply:
        if tick.poll and not unanswered:
            unanswered.append(tick)
            return LATE
        return OK

    ticks = rig.run(30, servo=first_poll_late)

    polled = [i for i, (tick, _) in enumerate(ticks) if tick.poll]
    assert polled[1] == polled[0] + 1  # asked again at once
    assert polled[2] - polled[1] == math.ceil(1.0 / (SETTINGS.state_poll_hz * PERIOD))


@pytest.mark.parametrize(
    ("safety", "robot", "reason", "detail"),
    [
        (SafetyMode.PROTECTIVE_STOP, RobotMode.RUNNING, FaultReason.SAFETY_MODE, "safety mode is ProtectiveStop"),
        (SafetyMode.ROBOT_EMERGENCY_STOP, RobotMode.IDLE, FaultReason.SAFETY_MODE, "safety mode is RobotEmergencyStop"),
        (SafetyMode.REDUCED_MODE, RobotMode.IDLE, FaultReason.ROBOT_MODE, "robot mode is Idle"),
        (SafetyMode.REDUCED_MODE, RobotMode.RUNNING, None, None),
    ],
)
def test_a_polled_mode_that_forbids_motion_faults_the_stream(safety, robot, reason, detail):
    rig = Rig()
    ticks = rig.run(round(0.3 / PERIOD), safety=safety, robot=robot)

    faults = [d.fault for _, d in ticks if d is not None and d.fault is not None]

    assert rig.polls >= 1
    if reason is None:
        assert not faults and rig.core.armed
    else:
        assert len(faults) == 1 and faults[0].reason is reason and faults[0].detail == detail
        assert rig.polls == 1  # the first poll faulted, nothing was sent after it


def test_a_sample_the_limiter_refuses_is_a_fault_and_nothing_goes_out():
    rig = Rig()
    good = minimum_jerk(HOME, HOME + OFFSET, 0.2, {"approach": 0.0})
    qd = good.qd.copy()
    qd[3, 0] = np.nan
    rig.core.execute(1, replace(good, qd=qd))
    rig.run(3)

    tick, decision = rig.tick()

    assert decision is None and tick.target is None and tick.fault is not None
    assert tick.fault.reason is FaultReason.LIMITER and "velocity target" in tick.fault.detail
    assert rig.core.fault is tick.fault and rig.core.state is ServoState.FAULTED


def test_after_a_fault_stops_are_retried_with_a_doubling_pause_until_acknowledged():
    settings = replace(SETTINGS, reconnect_backoff_min_s=0.1, reconnect_backoff_max_s=0.3)
    core = ServoCore(LIMITS, settings)
    core.arm(0.0, HOME.copy())
    first = ServoFault(FaultReason.INTERNAL_ERROR, "a sink failed", 1.0)

    assert core.enter_fault(first) and not core.enter_fault(ServoFault(FaultReason.LIMITER, "later", 1.1))
    assert core.fault is first and core.stop_pending and core.step(1.0).stop
    pauses = []
    now = 1.0
    for _ in range(4):
        core.stop_failed(now)
        pause = next(p / 1000 for p in range(1, 1000) if core.step(now + p / 1000).stop)
        pauses.append(pause)
        now += pause
    assert pauses == pytest.approx([0.1, 0.2, 0.3, 0.3])  # doubling, up to the reconnect maximum
    core.stop_acknowledged()
    assert _idle(core.step(100.0)) and core.fault is first

    armed = core.arm(200.0, HOME.copy())
    assert core.armed and core.fault is None and armed.t == 200.0
    core.enter_fault(ServoFault(FaultReason.NO_REPLY, "again", 201.0))
    core.stop_failed(201.0)
    assert not core.step(201.099).stop and core.step(201.101).stop  # a new fault starts from the shortest pause


def test_leaving_the_stream_needs_a_stop_only_while_it_moves():
    rig = Rig()
    assert not rig.core.moving
    trajectory = minimum_jerk(HOME, HOME + OFFSET, 1.2, {"approach": 0.0})
    rig.core.execute(1, trajectory)
    assert rig.core.moving
    rig.run(len(trajectory))
    assert rig.core.moving  # the last sample is out: the limiter is not quite at rest yet
    rig.run(10)
    assert not rig.core.moving
    rig.core.close()
    assert rig.core.state is ServoState.DISARMED and _idle(rig.core.step(rig.now))


def test_arming_is_refused_unless_running_with_motion_allowed():
    assert arming_refusal(RobotMode.RUNNING, SafetyMode.NORMAL, 1.0) is None
    assert arming_refusal(RobotMode.RUNNING, SafetyMode.REDUCED_MODE, 1.0) is None
    robot = arming_refusal(RobotMode.IDLE, SafetyMode.PROTECTIVE_STOP, 1.0)
    assert robot is not None and robot.reason is FaultReason.ROBOT_MODE and "robot mode is Idle" in robot.detail
    safety = arming_refusal(RobotMode.RUNNING, SafetyMode.PROTECTIVE_STOP, 1.0)
    assert safety is not None and safety.reason is FaultReason.SAFETY_MODE
    assert str(safety) == "safety_mode: cannot arm: safety mode is ProtectiveStop"


def test_disarmed_after_leaving_servo_mode():
    rig = Rig()
    disarmed = rig.core.disarmed(rig.now)
    tick, decision = rig.tick()
    assert disarmed.t == rig.now - PERIOD and not rig.core.armed and _idle(tick) and decision is None


def _idle(tick: Tick) -> bool:
    return tick.target is None and not tick.poll and not tick.stop and tick.fault is None
