"""The servo loop against the simulated ARCS controller over real sockets.

Every test of a running loop runs twice: on `ServoLoop` (the thread) and on `ServoProcess` (the same loop
in a process of its own, as the daemon runs it), which must behave the same seen from outside. What the
controller received (its servo log of accepted targets) is the ground truth: a stream within
limits arrives unchanged, phases are announced as their first sample goes out, and every fault stops
the stream, gets stopJoint through and leaves servo mode. No timing is asserted here; the timing
figures come from `benchmarks/bench_servo_timing.py`.
"""

from __future__ import annotations

import contextlib
import json
import queue
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from sim_controller import PoweredController

from harvestd.config import ArmConfig, Config
from harvestd.control.limiter import JointLimits
from harvestd.drivers.aubo_sync import AuboSyncClient
from harvestd.drivers.json_stream import JsonStreamDecoder
from harvestd.servo.loop import ServoLoop
from harvestd.servo.messages import (
    Armed,
    ArmStopped,
    FaultReason,
    MotionFinished,
    PhaseEntered,
    ServoEvent,
    ServoFault,
    ServoSample,
    ServoStateError,
)
from harvestd.servo.process import ServoProcess
from harvestd.servo.samples import SampleRing
from harvestd.servo.settings import ServoSettings
from harvestd.servo.statistics import RollingTiming
from harvestd.servo.trajectory import StreamTrajectory

CONFIG = Config()
HOME = np.radians(CONFIG.arm.home_deg)
LIMITS = JointLimits.from_arm_config(CONFIG.arm)
SETTINGS = ServoSettings.from_config(CONFIG)
WAIT_S = 5.0  # an upper bound for waits, never a timing assertion


class EventLog:
    """The loop's events as they come (the callback runs on the servo thread and must not block)."""

    def __init__(self) -> None:
        self.queue: queue.SimpleQueue[ServoEvent] = queue.SimpleQueue()
        self.seen: list[ServoEvent] = []

    def __call__(self, event: ServoEvent) -> None:
        self.queue.put(event)

    def wait_for(self, kind: type) -> ServoEvent:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            try:
                event = self.queue.get(timeout=0.05)
            except queue.Empty:
                continue
            self.seen.append(event)
            if isinstance(event, kind):
                return event
        raise AssertionError(f"no {kind.__name__} event; saw {self.seen}")


@pytest.fixture
def events() -> EventLog:
    return EventLog()


@pytest.fixture(params=["thread", "process"])
def loop(
    request: pytest.FixtureRequest, controller: PoweredController, events: EventLog
) -> Iterator[ServoLoop | ServoProcess]:
    servo: ServoLoop | ServoProcess
    if request.param == "thread":
        servo = ServoLoop(AuboSyncClient(controller.host, controller.port), LIMITS, SETTINGS, on_event=events)
    else:
        servo = ServoProcess(arm_at(controller), LIMITS, SETTINGS, on_event=events)
    servo.start()
    yield servo
    servo.stop()


def arm_at(controller: PoweredController) -> ArmConfig:
    return replace(CONFIG.arm, host=controller.host, port=controller.port)


def _wait_for(condition: Callable[[], bool], timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        time.sleep(0.01)


def minimum_jerk(q0: np.ndarray, q1: np.ndarray, duration: float, phases: dict[str, float]) -> StreamTrajectory:
    """A smooth in-limit stream; `phases` maps a label to the fraction of the duration where it starts."""
    n = round(duration / 0.008) + 1
    s = np.linspace(0.0, 1.0, n)[:, None]
    q = q0 + (q1 - q0) * (10 * s**3 - 15 * s**4 + 6 * s**5)
    starts = sorted(phases.items(), key=lambda item: item[1])
    labels = [next(label for label, start in reversed(starts) if i / (n - 1) >= start) for i in range(n)]
    return StreamTrajectory.from_samples(q, labels)


OFFSET = np.array([0.4, -0.3, 0.25, 0.35, -0.4, 0.5])


def test_an_in_limit_stream_reaches_the_controller_unchanged(controller, loop, events):
    ring = loop.subscribe()
    armed_q = loop.arm().result(WAIT_S)
    np.testing.assert_allclose(armed_q, HOME, atol=1e-9)
    trajectory = minimum_jerk(HOME, HOME + OFFSET, 1.2, {"approach": 0.0, "cut": 0.5, "retract": 0.8})

    finished = loop.execute(trajectory).result(WAIT_S)

    assert finished.completed and finished.samples_sent == len(trajectory)
    log = controller.servo_log()[:, 1:]
    start = int(np.argmin(np.abs(log - trajectory.q[1]).max(axis=1))) - 1
    np.testing.assert_allclose(log[start : start + len(trajectory)], trajectory.q, atol=1e-6)
    np.testing.assert_allclose(log[:start], np.broadcast_to(HOME, (start, 6)), atol=1e-9)  # held before
    phases = [e for e in events.seen + _drain(events) if isinstance(e, PhaseEntered)]
    assert [(p.phase, p.index) for p in phases] == [
        ("approach", 0),
        ("cut", trajectory.phase.index("cut")),
        ("retract", trajectory.phase.index("retract")),
    ]
    samples = ring.drain()
    sent = np.array([s.q_cmd for s in samples])
    assert len(samples) >= len(trajectory)
    np.testing.assert_allclose(sent[-1], HOME + OFFSET, atol=1e-9)
    assert all(isinstance(s, ServoSample) and s.q.shape == (6,) for s in samples)


def test_the_stream_holds_after_a_motion_and_hold_brakes_within_limits(controller, loop, events):
    loop.arm().result(WAIT_S)
    trajectory = minimum_jerk(HOME, HOME + OFFSET, 2.0, {"approach": 0.0})
    motion = loop.execute(trajectory)
    events.wait_for(PhaseEntered)
    time.sleep(0.5)

    held_q = loop.hold().result(WAIT_S)

    finished = motion.result(WAIT_S)
    assert not finished.completed and 0 < finished.samples_sent < len(trajectory)
    count = len(controller.servo_log())
    _wait_for(lambda: len(controller.servo_log()) > count + 10)
    log = controller.servo_log()[:, 1:]
    np.testing.assert_allclose(log[-10:], np.broadcast_to(held_q, (10, 6)), atol=1e-12)  # holding still
    speeds = np.abs(np.diff(log, axis=0)) / SETTINGS.period_s
    assert np.all(speeds <= np.asarray(LIMITS.max_velocity) + 1e-6)
    accelerations = np.abs(np.diff(log, 2, axis=0)) / SETTINGS.period_s**2
    assert np.all(accelerations <= np.asarray(LIMITS.max_acceleration) * 1.01 + 1e-6)


def test_a_trajectory_is_refused_unless_armed_and_starting_at_the_arm(loop):
    trajectory = minimum_jerk(HOME, HOME + OFFSET, 0.2, {"approach": 0.0})
    with pytest.raises(ServoStateError, match="disarmed"):
        loop.execute(trajectory).result(WAIT_S)
    loop.arm().result(WAIT_S)
    far = minimum_jerk(HOME + 0.1, HOME + OFFSET, 0.2, {"approach": 0.0})
    with pytest.raises(ServoStateError, match=r"starts 5\.7 degrees from the arm"):
        loop.execute(far).result(WAIT_S)
    with pytest.raises(ValueError, match="not the servo period"):
        loop.execute(replace(trajectory, dt=0.004))


def test_a_protective_stop_faults_the_stream_and_rearming_waits_for_the_unlock(controller, loop, events):
    loop.arm().result(WAIT_S)
    motion = loop.execute(minimum_jerk(HOME, HOME + OFFSET, 3.0, {"approach": 0.0}))
    events.wait_for(PhaseEntered)

    controller.control.call("Sim.triggerProtectiveStop")

    fault = events.wait_for(ServoFault)
    assert fault.reason in (FaultReason.CALL_REFUSED, FaultReason.SAFETY_MODE)
    with pytest.raises(ServoFault):
        motion.result(WAIT_S)
    events.wait_for(ArmStopped)
    assert controller.sim.state().servo_mode == 0
    accepted = controller.sim.state().counters["servo_accepted"]
    with pytest.raises(ServoFault, match="safety mode is ProtectiveStop"):
        loop.arm().result(WAIT_S)
    assert _same_fault(loop.fault, fault) and not loop.armed

    controller.control.call("rob1.RobotManage.setUnlockProtectiveStop")
    loop.arm().result(WAIT_S)
    _wait_for(lambda: controller.sim.state().counters["servo_accepted"] > accepted)
    assert loop.armed and loop.fault is None


def test_a_silent_controller_stops_the_stream_and_gets_stop_joint_when_it_answers_again(controller, loop, events):
    loop.arm().result(WAIT_S)
    motion = loop.execute(minimum_jerk(HOME, HOME + OFFSET, 3.0, {"approach": 0.0}))
    events.wait_for(PhaseEntered)

    controller.control.call("Sim.stall", [0.6])

    fault = events.wait_for(ServoFault)
    assert fault.reason is FaultReason.NO_REPLY
    assert "3 replies in a row later than 24 ms" in fault.detail
    with pytest.raises(ServoFault):
        motion.result(WAIT_S)
    events.wait_for(ArmStopped)
    state = controller.sim.state()
    assert state.servo_mode == 0
    counted = state.counters["servo_accepted"] + state.counters["servo_refused"]
    time.sleep(0.2)
    state = controller.sim.state()
    assert state.counters["servo_accepted"] + state.counters["servo_refused"] == counted  # nothing more sent


def test_a_dropped_connection_is_a_fault_and_the_loop_reconnects_to_stop_and_rearm(controller, loop, events):
    loop.arm().result(WAIT_S)
    events.wait_for(Armed)

    controller.control.call("Sim.closeConnections")

    fault = events.wait_for(ServoFault)
    assert fault.reason is FaultReason.CONNECTION_LOST
    events.wait_for(ArmStopped)
    controller.control.connect()
    assert controller.sim.state().servo_mode == 0
    np.testing.assert_allclose(loop.arm().result(WAIT_S), HOME, atol=1e-9)
    assert controller.sim.state().servo_mode == 1


def test_stop_leaves_servo_mode_and_joins_the_thread(controller, loop):
    loop.arm().result(WAIT_S)
    assert controller.sim.state().servo_mode == 1 and loop.alive

    loop.stop()

    assert controller.sim.state().servo_mode == 0
    assert not loop.alive
    with pytest.raises(ServoStateError, match="not running"):
        loop.arm().result(WAIT_S)


def test_disarm_brakes_then_leaves_servo_mode(controller, loop, events):
    loop.arm().result(WAIT_S)
    motion = loop.execute(minimum_jerk(HOME, HOME + OFFSET, 2.0, {"approach": 0.0}))
    events.wait_for(PhaseEntered)

    loop.disarm().result(WAIT_S)

    assert not motion.result(WAIT_S).completed
    assert controller.sim.state().servo_mode == 0 and not loop.armed
    assert loop.statistics().ticks > 0


def test_loop_statistics_describe_the_window():
    timing = RollingTiming(capacity=5)
    for i, (wake, late, reply) in enumerate(
        [(0.000, 0.0001, 0.0005), (0.008, 0.0002, 0.0004), (0.016, 0.0003, None), (0.030, 0.0060, 0.0009)]
    ):
        assert timing.ticks == i
        timing.record(wake, late, reply)
    timing.missed, timing.late_replies = 1, 1

    stats = timing.snapshot("SCHED_FIFO priority 80")

    assert stats.period_p50_ms == pytest.approx(8.0)
    assert stats.period_max_ms == pytest.approx(14.0)
    assert stats.rate_hz == pytest.approx(3 / 0.030)
    assert stats.lateness_max_ms == pytest.approx(6.0)
    assert stats.reply_max_ms == pytest.approx(0.9) and stats.reply_p50_ms == pytest.approx(0.5)
    message = stats.to_json()
    assert {"rate_hz", "period_p50_ms", "period_p99_ms", "period_max_ms", "missed"} <= set(message)
    assert message["missed"] == 1 and message["realtime"] == "SCHED_FIFO priority 80"
    for wake in (0.040, 0.048, 0.056):  # the window keeps the last five ticks
        timing.record(wake, 0.0, 0.0005)
    assert timing.snapshot().period_max_ms == pytest.approx(14.0)
    timing.record(0.064, 0.0, 0.0005)
    assert timing.snapshot().period_max_ms == pytest.approx(10.0)


def test_a_sample_ring_drops_the_oldest_and_counts():
    ring = SampleRing(capacity=3)
    for i in range(5):
        ring.offer(ServoSample(float(i), np.zeros(6), np.zeros(6), np.zeros(6)))
    assert [s.t for s in ring.drain()] == [2.0, 3.0, 4.0]
    assert ring.dropped == 2 and ring.drain() == []


def test_a_plan_trajectory_becomes_a_stream_with_derivatives():
    q = [[0.0] * 6, [0.008] + [0.0] * 5, [0.016 + 0.001] + [0.0] * 5]
    stream = StreamTrajectory.from_plan({"dt": 0.008, "q": q, "phase": ["approach", "cut", "cut"]})
    assert stream.phase == ("approach", "cut", "cut") and stream.duration_s == pytest.approx(0.024)
    assert stream.qd[0, 0] == 0.0 and stream.qd[-1, 0] == 0.0  # at rest at both ends
    assert stream.qd[1, 0] > 0.0 and stream.qdd.shape == (3, 6)
    with pytest.raises(ValueError, match="2 phase labels for 3 samples"):
        StreamTrajectory.from_plan({"dt": 0.008, "q": q, "phase": ["approach", "cut"]})
    with pytest.raises(ValueError, match="6-joint samples"):
        StreamTrajectory.from_samples([[0.0] * 5])
    with pytest.raises(ValueError, match="not finite"):
        StreamTrajectory.from_samples([[float("nan")] * 6])


def _same_fault(a: ServoFault | None, b: ServoEvent) -> bool:
    """The same fault (across the servo process's pipe each message brings its own copy)."""
    if not (isinstance(a, ServoFault) and isinstance(b, ServoFault)):
        return False
    return (a.reason, a.detail, a.t) == (b.reason, b.detail, b.t)


def _drain(events: EventLog) -> list[ServoEvent]:
    out = []
    while True:
        try:
            out.append(events.queue.get_nowait())
        except queue.Empty:
            return out


def test_motion_finished_is_reported_once_per_motion(loop, events):
    loop.arm().result(WAIT_S)
    for _ in range(2):
        loop.execute(minimum_jerk(HOME, HOME, 0.1, {"approach": 0.0})).result(WAIT_S)
    time.sleep(0.05)
    finished = [e for e in events.seen + _drain(events) if isinstance(e, MotionFinished)]
    assert [f.motion_id for f in finished] == [1, 2] and all(f.completed for f in finished)


class BrokenSink:
    """A sample consumer with a bug: its exception inside the tick must stop the arm, not the process."""

    def offer(self, sample: ServoSample) -> None:
        raise RuntimeError("bug in a sink")


def test_an_unexpected_error_in_a_tick_stops_the_arm_and_reports_why(controller, loop, events):
    loop.arm().result(WAIT_S)
    motion = loop.execute(minimum_jerk(HOME, HOME + OFFSET, 2.0, {"approach": 0.0}))
    events.wait_for(PhaseEntered)
    loop.add_sink(BrokenSink())

    fault = events.wait_for(ServoFault)

    assert fault.reason is FaultReason.INTERNAL_ERROR and "bug in a sink" in fault.detail
    with pytest.raises(ServoFault):
        motion.result(WAIT_S)
    events.wait_for(ArmStopped)
    assert not loop.armed
    if isinstance(loop, ServoLoop):  # the tick's error ended the thread; in the process it was the daemon's sink
        _wait_for(lambda: not loop.alive)
    count = len(controller.servo_log())
    time.sleep(0.1)
    assert len(controller.servo_log()) == count  # nothing streamed after the fault
    assert controller.control.call("rob1.MotionControl.getServoModeSelect") == 0


# What the pipelined-only controller answers at once (a settled, running arm).
SETTLED_ANSWERS = {
    "getRobotModeType": "Running",
    "getSafetyModeType": "Normal",
    "setServoModeSelect": 0,
    "stopJoint": 0,
}
MODES = ["getSafetyModeType", "getRobotModeType"]


class PipelinedOnlyController:
    """A controller that answers a servoJoint only once the getJointPositions after it has arrived.

    A loop that waited for servoJoint's reply before asking for the joints would get no reply at all; one
    that sends a tick's calls as one batch is answered at once. Every read's method names are kept.
    """

    def __init__(self) -> None:
        self.reads: list[list[str]] = []
        self._q = HOME.tolist()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.host, self.port = self._listener.getsockname()[:2]
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        with contextlib.suppress(OSError):
            conn, _ = self._listener.accept()
            decoder, held = JsonStreamDecoder(), None
            with conn:
                while data := conn.recv(65536):
                    requests = decoder.feed(data)
                    self.reads.append([request["method"].rsplit(".", 1)[1] for request in requests])
                    for request in requests:
                        name = request["method"].rsplit(".", 1)[1]
                        if name == "servoJoint":
                            held, self._q = request, request["params"][0]
                        elif name == "getJointPositions":
                            out = [] if held is None else [_reply(held, 0)]
                            conn.sendall(b"".join([*out, _reply(request, self._q)]))
                            held = None
                        else:
                            conn.sendall(_reply(request, SETTLED_ANSWERS[name]))

    def close(self) -> None:
        self._listener.close()
        self._thread.join(WAIT_S)


def _reply(request: dict[str, Any], result: Any) -> bytes:
    return json.dumps({"jsonrpc": "2.0", "id": request["id"], "result": result}).encode()


def test_each_tick_sends_its_target_read_back_and_mode_poll_as_one_batch():
    controller = PipelinedOnlyController()
    lenient = replace(SETTINGS, reply_timeout_s=1.0)  # a stall of the loaded VM must not look like a lost reply
    loop = ServoLoop(AuboSyncClient(controller.host, controller.port), LIMITS, lenient)
    loop.start()
    try:
        loop.arm().result(WAIT_S)
        _wait_for(lambda: sum("servoJoint" in read for read in controller.reads) >= 50)
        assert loop.armed and loop.fault is None, loop.fault
    finally:
        loop.stop()
        controller.close()

    ticks = [read for read in controller.reads if "servoJoint" in read]
    plain = ["servoJoint", "getJointPositions"]
    polled = [*plain, *MODES]
    assert all(read in (plain, polled) for read in ticks), ticks  # one write a tick, the target first
    assert ticks.count(polled) >= 2 and ticks.count(plain) > ticks.count(polled)  # the poll at 10 Hz, not every tick
