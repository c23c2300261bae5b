"""The daemon in this process against the simulated controller (a real TCP server) and the simulated world.

Start-up brings the arm up homed and idle in servo mode; `start` harvests (a pick goes all the way to
the bin, as the world's ground truth confirms); `pause` on the way in holds the arm and `resume` goes
on; SIGTERM (the real signal, to this process) stops the arm mid-motion and leaves servo mode. A
protective stop and a dropped connection are faults the daemon holds, state `fault` with the reason
and no servo target sent, until `resume` or `home` recovers.

The waits are upper bounds, never timing assertions.
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import os
import signal
import socket
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from sim_controller import WorldController

from harvestd.commands.run import WorldScene
from harvestd.config import Config, ServoConfig, ZenohConfig
from harvestd.control.acceptance import STREAM_LIMIT_MARGIN_RAD, near_joint_limit
from harvestd.control.limiter import JointLimits
from harvestd.control.time_parameterization import limit_violation
from harvestd.daemon import Daemon
from harvestd.harvest_cycle import Lookahead, joint_move, resumed
from harvestd.outcomes import MATCH_RADIUS_M, Outcome, Summary, TrussResult
from harvestd.servo.stream_check import TRACKING_TOLERANCE_RAD, tracking_deviation
from harvestd.servo.trajectory import StreamTrajectory
from harvestd.states import State
from sim_drivers.world import WorldEventKind

WAIT_S = 60.0
HOME = tuple(np.radians(Config().arm.home_deg))
SEED = 8  # a greenhouse whose best-scored ripe truss the planner accepts
# This VM's host stalls its cores now and then for tens of milliseconds; these tests are about behaviour, not
# timing, so the stream tolerates longer silences than the defaults before it calls the controller lost.
LENIENT_SERVO = ServoConfig(reply_timeout_s=0.25, max_missed_replies=4)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Rig(WorldController):
    """The simulated controller with the world on its tool outputs, a control connection, and a daemon's config."""

    def __init__(self) -> None:
        super().__init__(SEED)
        base = self.base
        self.config = dataclasses.replace(
            base,
            arm=dataclasses.replace(base.arm, host=self.host, port=self.port, reconnect_backoff_max_s=0.5),
            zenoh=ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",)),
            servo=LENIENT_SERVO,
        )
        self.lines: list[str] = []

    def daemon(self) -> Daemon:
        return Daemon(self.config, scene_source=WorldScene(self.world), say=self.lines.append)

    def servo_targets(self) -> int:
        return int(self.control.call("Sim.getState")["servo_log_next"])


@pytest.fixture
def rig() -> Iterator[Rig]:
    rig = Rig()
    try:
        yield rig
    finally:
        rig.close()


async def wait_for(condition: Callable[[], bool], what: str, timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


async def command_until_accepted(daemon: Daemon, verb: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not (reply := await daemon.command(verb, {})).accepted:
        assert "not connected yet" in reply.reason, reply.reason
        assert time.monotonic() < deadline, f"{verb} still refused: {reply.reason}"
        await asyncio.sleep(0.05)


async def started(daemon: Daemon) -> asyncio.Task[int]:
    task = asyncio.create_task(daemon.run())
    ready = asyncio.create_task(daemon.wait_started())
    await asyncio.wait({task, ready}, timeout=WAIT_S, return_when=asyncio.FIRST_COMPLETED)
    if task.done():
        task.result()
    assert ready.done(), "the daemon did not start"
    return task


async def test_start_up_a_paused_pick_and_sigterm_that_stops_the_arm_and_leaves_servo_mode(rig):
    daemon = rig.daemon()
    run = await started(daemon)
    state = rig.sim.state()
    assert daemon.states.state is State.IDLE
    assert state.servo_mode == 1 and state.mode == "Running"
    assert np.allclose(state.q, HOME, atol=1e-3)
    assert any(line.startswith("ready: servo loop ") for line in rig.lines)

    refused = await daemon.command("resume", {})
    assert not refused.accepted and refused.reason == "resume: not paused"
    reply = await daemon.command("start", {})
    assert reply.accepted and reply.state.mode == "perceiving"

    await wait_for(lambda: daemon.states.state is State.APPROACHING, "the first approach")
    assert (await daemon.command("pause", {})).accepted
    await wait_for(lambda: daemon.states.state is State.PAUSED, "paused")
    await wait_for(lambda: rig.sim.state().steady, "the arm at rest")
    held, q_held = rig.servo_targets(), rig.sim.state().q
    await asyncio.sleep(0.3)
    assert np.allclose(rig.sim.state().q, q_held, atol=1e-6)  # held still
    assert rig.servo_targets() > held  # by the stream, which goes on
    resumed = await daemon.command("resume", {})
    assert resumed.accepted and resumed.state.mode == "planning"  # again, from where the arm stopped

    # Cut and held, then let go at the end of the place phase (into the bin, if the arm got there).
    released = (WorldEventKind.HARVESTED, WorldEventKind.DROPPED)
    await wait_for(lambda: any(e.kind in released for e in rig.world.events()), "a truss cut, carried and let go")
    assert rig.world.events()[0].kind is WorldEventKind.HELD
    await wait_for(lambda: len(daemon.cycle.book.results) >= 1, "the first truss's outcome")
    first = daemon.cycle.book.results[0]
    assert first.ok, rig.lines
    assert first.line() in rig.lines

    # The next motion (the next truss's approach, or homing at the end): SIGTERM in the middle of it.
    await wait_for(lambda: daemon.states.state in (State.APPROACHING, State.HOMING), "the next motion")
    await wait_for(lambda: not rig.sim.state().steady, "the arm moving")
    os.kill(os.getpid(), signal.SIGTERM)
    assert await asyncio.wait_for(run, WAIT_S) == 0
    assert rig.sim.state().servo_mode == 0  # left servo mode
    targets = rig.servo_targets()
    await asyncio.sleep(0.2)
    assert rig.servo_targets() == targets  # no target after shutdown
    await wait_for(lambda: rig.sim.state().steady, "the arm braked to rest", timeout=5.0)
    assert rig.lines[-1].startswith("summary: picked ")


async def test_a_controller_fault_is_held_without_motion_until_resume_or_home(rig):
    daemon = rig.daemon()
    run = await started(daemon)

    rig.control.call("Sim.triggerProtectiveStop")
    await wait_for(lambda: daemon.states.state is State.FAULT, "the fault")
    # Seen by the mode poll or by the controller refusing the next target, whichever comes first.
    assert daemon.states.snapshot.fault.startswith(("safety_mode: safety mode is ProtectiveStop", "call_refused"))
    await wait_for(lambda: rig.sim.state().servo_mode == 0, "servo mode left after the stop")
    targets = rig.servo_targets()
    await asyncio.sleep(0.3)
    assert rig.servo_targets() == targets  # nothing streamed while the fault is held
    refused = await daemon.command("start", {})
    assert not refused.accepted and refused.reason.startswith("start: in fault (")

    resumed = await daemon.command("resume", {})
    assert resumed.accepted and resumed.state.mode == "homing"
    await wait_for(lambda: daemon.states.state in (State.PERCEIVING, State.PLANNING, State.APPROACHING), "harvesting")
    assert rig.sim.state().safety == "Normal" and rig.servo_targets() > targets
    assert (await daemon.command("stop", {})).accepted
    assert daemon.states.state is State.IDLE

    rig.control.call("Sim.closeConnections")
    await wait_for(lambda: daemon.states.state is State.FAULT, "the lost connection as a fault")
    assert daemon.states.snapshot.fault.startswith(("connection_lost", "no_reply"))
    await command_until_accepted(daemon, "home")  # refused until the driver has reconnected
    await wait_for(lambda: daemon.states.state is State.IDLE, "homed and idle again")
    assert rig.sim.state().servo_mode == 1
    assert daemon.faults == 2

    daemon.request_shutdown()
    assert await asyncio.wait_for(run, WAIT_S) == 0
    assert rig.world.held is None  # the gripper was opened on the way out of the faults


async def test_a_stop_or_a_shutdown_mid_motion_leaves_no_task_pending(rig, caplog):
    def phase_waits() -> list[asyncio.Task]:
        return [t for t in asyncio.all_tasks() if not t.done() and "Queue.get" in repr(t.get_coro())]

    daemon = rig.daemon()
    run = await started(daemon)
    for ending in ("stop", "shutdown"):
        assert (await daemon.command("start", {})).accepted
        await wait_for(lambda: daemon.states.state is State.APPROACHING, "the approach")
        await wait_for(lambda: not rig.sim.state().steady, "the arm moving")
        if ending == "stop":
            assert (await daemon.command("stop", {})).accepted
        else:
            daemon.request_shutdown()
            assert await asyncio.wait_for(run, WAIT_S) == 0
        await asyncio.sleep(0.1)
        assert phase_waits() == [], ending
        gc.collect()  # a task left pending is destroyed here, and asyncio says so
        assert "Task was destroyed but it is pending" not in caplog.text, ending


# --- the cycle's pure parts: homing moves and plans made ahead ---------------------------------------------


def test_a_joint_move_goes_from_rest_to_rest_within_the_limits_it_is_given():
    limits = JointLimits.from_arm_config(Config().arm)
    slow = dataclasses.replace(limits, max_velocity=(1.0,) * 6, max_acceleration=(2.0,) * 6)
    start, goal = np.zeros(6), np.array(HOME)
    move = joint_move(start, goal, slow, 0.008, "home")
    assert np.allclose(move.q[0], start) and np.allclose(move.q[-1], goal, atol=1e-9)
    assert set(move.phase) == {"home"}
    assert limit_violation(move.q, 0.008, slow) is None
    assert limit_violation(move.q, 0.008, dataclasses.replace(slow, max_velocity=(0.9,) * 6)) is not None
    assert np.allclose(move.qd[[0, -1]], 0.0, atol=1e-6)


def pick_like_way() -> StreamTrajectory:
    """A pick's stream from its cut on, at the planning limits: at rest on the pick pose, out, to the bin."""
    plans = JointLimits.for_plans(Config())
    pick = np.array(HOME) + np.array([0.3, -0.2, 0.1, 0.0, 0.2, 0.0])
    out = pick + np.array([0.0, 0.2, -0.3, 0.1, 0.0, 0.0])
    place = out + np.array([1.2, -0.3, 0.4, 0.0, -0.5, 0.3])
    retract, to_bin = joint_move(pick, out, plans, 0.008, "retract"), joint_move(out, place, plans, 0.008, "place")
    q = np.vstack([np.tile(pick, (60, 1)), retract.q[1:], to_bin.q[1:]])
    return StreamTrajectory.from_samples(q, ("cut",) * 60 + retract.phase[1:] + to_bin.phase[1:], 0.008)


@pytest.mark.parametrize("where", ["on the pick pose", "retracting", "placing", "over the bin"])
def test_the_rest_of_a_way_out_goes_on_from_where_the_arm_stopped_as_the_servo_loop_sends_it(where):
    way = pick_like_way()
    stopped = {"on the pick pose": 30, "retracting": 95, "placing": 170, "over the bin": len(way) - 1}[where]
    q_now = way.q[stopped] + 0.01  # braked past the last target
    limits, plans = JointLimits.from_arm_config(Config().arm), JointLimits.for_plans(Config())
    rest = resumed(way, 59, q_now, plans)
    assert np.allclose(rest.q[0], q_now) and np.allclose(rest.q[-1], way.q[-1])
    assert "cut" not in rest.phase and rest.phase[-1] == "place"
    assert tracking_deviation(rest.q, rest.phase, 0.008, limits) <= TRACKING_TOLERANCE_RAD  # sent as it is
    assert limit_violation(rest.q, 0.008, limits) is None
    off_way = np.min(np.max(np.abs(rest.q[:, None, :] - way.q[None, 59:, :]), axis=2), axis=1)
    assert np.max(off_way) <= 0.01 + np.max(np.abs(np.diff(way.q, axis=0)))  # along it, from where it stopped
    jumped = np.vstack([joint_move(q_now, way.q[stopped], plans, 0.008, "x").q, way.q[stopped + 1 :]])
    if where in ("retracting", "placing"):  # streamed from rest as it was planned, at speed, it would not be
        assert tracking_deviation(jumped, ("x",) * len(jumped), 0.008, limits) > TRACKING_TOLERANCE_RAD


def test_a_plan_made_ahead_fits_only_its_own_target_from_where_it_starts():
    q_end = np.array(HOME)
    ahead = Lookahead((0.1, -0.55, 0.2), q_end, plan=None)  # type: ignore[arg-type]
    assert ahead.fits((0.1 + MATCH_RADIUS_M / 2, -0.55, 0.2), q_end + 1e-4)
    assert "another target" in ahead.misfit((0.1 + 2 * MATCH_RADIUS_M, -0.55, 0.2), q_end)
    assert "rad from where that plan starts" in ahead.misfit((0.1, -0.55, 0.2), q_end + 0.01)


def test_a_stream_that_runs_a_joint_to_its_limit_is_not_sent():
    limits = JointLimits.from_arm_config(Config().arm)
    q = np.tile(np.array(HOME), (5, 1))
    assert near_joint_limit(q, limits) is None
    q[3, 3] = limits.upper[3] - STREAM_LIMIT_MARGIN_RAD / 2  # at the limit: the controller would stop the arm
    reason = near_joint_limit(q, limits)
    assert reason is not None and reason.startswith("the trajectory runs joint 4 to 174.8 deg")


def test_the_lines_say_where_a_cycle_went_and_what_each_fault_was():
    steps = (("perceive", 0.31), ("plan", 0.0))
    picked = TrussResult(1, (0.1, -0.55, 0.2), Outcome.PICKED, 1, 5.4, 0.012, phases=steps)
    assert picked.line() == "truss 1: picked in 5.4 s (plan 12 ms) [perceive 0.3, plan 0.0]"
    summary = Summary.of([picked], 2, ["no_reply: 3 replies in a row later than 24 ms", "camera: timeout"])
    assert summary.line() == (
        "summary: picked 1 / 1 attempted, median cycle time 5.4 s, faults 2 "
        "(no_reply: 3 replies in a row later than 24 ms; camera: timeout)"
    )
    noted = Summary.of([picked], 0, notes=["recording incomplete: /dev/full: No space left on device; none of 9"])
    assert noted.line() == (
        "summary: picked 1 / 1 attempted, median cycle time 5.4 s, faults 0; "
        "recording incomplete: /dev/full: No space left on device; none of 9"
    )


def test_harvestd_plan_and_bench_accept_a_plan_as_the_daemon_streams_it():
    from harvestd.control.acceptance import StreamSamples, accepted
    from harvestd.control.pick_plan import PickPlan

    limits = JointLimits.from_arm_config(Config().arm)
    dt, t = 0.008, np.linspace(0.0, 1.0, 126)
    smooth = 10 * t**3 - 15 * t**4 + 6 * t**5  # from rest to rest in 1 s, peak speed 1.875 a second

    def plan(q: np.ndarray) -> PickPlan:
        stream = StreamSamples(q, ("approach",) * len(q), dt)
        return PickPlan(True, None, "ops", 0.01, (), None, tuple(q[-1]), 3, stream)

    # A gentle move goes out as planned; one that runs joint 4 to its limit is refused with the daemon's words.
    gentle = np.array(HOME) + 0.05 * smooth[:, None] * np.eye(6)[0]
    assert accepted(plan(gentle), limits).trajectory.q is gentle
    at_limit = gentle.copy()
    at_limit[:, 3] = limits.upper[3] - STREAM_LIMIT_MARGIN_RAD / 2
    refused = accepted(plan(at_limit), limits)
    assert not refused.ok and refused.trajectory is None and refused.reason.startswith("the trajectory runs joint 4")
    # A move a little too quick for the servo loop's limiter is streamed slowed, as the daemon would send it.
    quick = np.array(HOME) + (1.1 * limits.max_velocity[0] / 1.875 * smooth)[:, None] * np.eye(6)[0]
    slowed = accepted(plan(quick), limits)
    assert slowed.ok and len(slowed.trajectory.q) > len(quick)
