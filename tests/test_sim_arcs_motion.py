"""Motion of the simulated controller over raw sockets: servo codes and tracking, moves, stops, safety."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time

import numpy as np
import pytest
from sim_arcs_client import QUICK, RawClient, running, start_server, steady, wait_for

from sim_drivers.arcs.motion import TrapezoidMove, brake_step, track_step
from sim_drivers.arcs.robot import RobotMode, SafetyMode, SimRobot

SERVO = "rob1.MotionControl.servoJoint"
MOVE = "rob1.MotionControl.moveJoint"
LOOKAHEAD, GAIN = 0.05, 150.0
PERIOD = 0.008  # 125 Hz
VMAX = np.array([2.596, 2.596, 2.596, 3.110, 3.110, 3.110])
AMAX = np.full(6, 8.0)


@pytest.fixture
async def server():
    server = await start_server()
    yield server
    await server.stop()


@pytest.fixture
async def arm(server):
    """A client connected to a Running arm."""
    client = await RawClient.connect(server.port)
    await running(client)
    yield client
    await client.close()


async def servo(client: RawClient, q, lookahead: float = LOOKAHEAD, gain: float = GAIN) -> int:
    return await client.call(SERVO, list(q), 0.0, 0.0, PERIOD, lookahead, gain)


async def safety(client: RawClient) -> str:
    return await client.call("rob1.RobotState.getSafetyModeType")


# ---- servoJoint return codes ----


async def test_servo_joint_not_running(server):
    client = await RawClient.connect(server.port)
    try:
        assert await servo(client, [0.0] * 6) == -1
    finally:
        await client.close()


async def test_servo_joint_outside_servo_mode(arm):
    assert await servo(arm, [0.0] * 6) == -13
    assert await arm.call("rob1.MotionControl.setServoModeSelect", 1) == 0
    assert await servo(arm, [0.0] * 6) == 0
    assert await arm.call("rob1.MotionControl.setServoModeSelect", 0) == 0
    assert await servo(arm, [0.0] * 6) == -13


@pytest.mark.parametrize(("lookahead", "gain"), [(0.02, 150), (0.25, 150), (0.05, 90), (0.05, 210)])
async def test_servo_joint_bad_lookahead_or_gain(arm, lookahead, gain):
    assert await arm.call("rob1.MotionControl.setServoModeSelect", 1) == 0
    assert await servo(arm, [0.0] * 6, lookahead, gain) == -5
    assert await servo(arm, [0.0] * 6, 0.03, 100) == 0  # the range ends are valid
    assert await servo(arm, [0.0] * 6, 0.2, 200) == 0


async def test_servo_joint_jump_over_15_degrees(server, arm):
    assert await arm.call("rob1.MotionControl.setServoModeSelect", 1) == 0
    assert await servo(arm, [0.0, math.radians(16), 0, 0, 0, 0]) == -5  # first target: from the current position
    assert await servo(arm, [0.0, math.radians(14), 0, 0, 0, 0]) == 0
    assert await servo(arm, [0.0, math.radians(14), 0, 0, 0, math.radians(-15.5)]) == -5  # from the last target
    assert await servo(arm, [0.0, math.radians(28), 0, 0, 0, 0]) == 0
    assert await safety(arm) == "Normal"
    _, log = server.servo_log()
    assert len(log) == 2  # refused targets are not logged
    assert np.allclose(log[:, 2], np.radians([14, 28]))


async def test_servo_joint_beyond_the_limits_is_a_protective_stop(arm):
    assert await arm.call("Sim.setJointPositions", [0, 0, 0, 0, 0, math.radians(-170)]) == 0
    assert await arm.call("rob1.MotionControl.setServoModeSelect", 1) == 0
    assert await servo(arm, [0, 0, 0, 0, 0, math.radians(-176)]) == -5  # a small step, but past the limit
    assert await safety(arm) == "ProtectiveStop"
    assert await arm.call("rob1.MotionControl.getServoModeSelect") == 0
    assert await servo(arm, [0, 0, 0, 0, 0, math.radians(-170)]) == -1


# ---- planned servo tracking ----


async def test_a_125_hz_stream_is_tracked(server, arm):
    start = np.array([0.0, -0.3, -1.8, 0.0, -1.5, 0.0])
    assert await arm.call("Sim.setJointPositions", start.tolist()) == 0
    assert await arm.call("rob1.MotionControl.setServoModeSelect", 1) == 0
    travel = np.array([0.8, 0.5, -0.6, 0.9, 0.4, -1.0])
    duration = 1.2
    n = round(duration / PERIOD)
    # Smooth (cosine) profile: peak speed 1.3 rad/s, peak acceleration 3.4 rad/s^2, inside the limits.
    stream = [start + travel * 0.5 * (1 - math.cos(math.pi * k / n)) for k in range(1, n + 1)]
    errors = []
    t_first = time.monotonic()
    deadline = t_first
    for target in stream:
        assert await servo(arm, target) == 0
        q = np.asarray(await arm.call("rob1.RobotState.getJointPositions"))
        errors.append(np.max(np.abs(q - target)))
        deadline += PERIOD
        await asyncio.sleep(max(0.0, deadline - time.monotonic()))
    t_last = time.monotonic()
    await steady(arm)
    final = np.asarray(await arm.call("rob1.RobotState.getJointPositions"))
    assert np.max(np.abs(final - stream[-1])) < 1e-4
    # A small lag behind the latest target while streaming (the maximum allows for a stalled test loop).
    assert np.median(errors) < 0.01 and max(errors) < 0.1
    next_index, log = server.servo_log()
    assert next_index == len(stream)
    assert np.array_equal(log[:, 1:], np.asarray(stream))
    arrivals = log[:, 0]
    assert np.all(np.diff(arrivals) > 0) and t_first <= arrivals[0] and arrivals[-1] <= t_last


async def test_servo_tracking_obeys_the_limits(server, arm):
    assert await arm.call("rob1.MotionControl.setServoModeSelect", 1) == 0
    qd_seen = []
    target = np.zeros(6)
    while np.all(np.abs(target + math.radians(14)) < 3.0):  # a stream far too fast for the arm: 14 degrees per 8 ms
        target = target + math.radians(14)
        assert await servo(arm, target) == 0
        qd_seen.append(np.asarray(await arm.call("rob1.RobotState.getJointSpeeds")))
        await asyncio.sleep(PERIOD)
    assert np.all(np.abs(qd_seen) <= VMAX + 1e-9)
    await steady(arm)
    assert np.allclose(await arm.call("rob1.RobotState.getJointPositions"), target, atol=1e-4)
    assert await safety(arm) == "Normal"


# ---- moveJoint, stops ----


async def test_move_joint_reaches_its_target_on_a_straight_line(arm):
    start = np.zeros(6)
    goal = np.array([0.6, -0.4, 0.8, 0.0, 0.3, -0.5])
    assert await arm.call(MOVE, goal.tolist(), 4.0, 1.5, 0.0, 0.0) == 0
    assert await arm.call("rob1.RobotState.isSteady") is False
    ratios = []
    while not await arm.call("rob1.RobotState.isSteady"):
        q = np.asarray(await arm.call("rob1.RobotState.getJointPositions"))
        qd = np.asarray(await arm.call("rob1.RobotState.getJointSpeeds"))
        assert np.all(np.abs(qd) <= np.minimum(VMAX, 1.5) + 1e-9)
        moving = goal != 0
        ratios.append((q - start)[moving] / (goal - start)[moving])
        await asyncio.sleep(0.01)
    assert len(ratios) > 3
    assert all(np.ptp(r) < 1e-9 for r in ratios)  # all joints at the same fraction of their travel
    assert np.allclose(await arm.call("rob1.RobotState.getJointPositions"), goal, atol=1e-12)


async def test_move_joint_arguments(arm):
    assert await arm.call(MOVE, [0.1] * 6, 0.0, 1.0, 0.0, 0.0) == -5
    assert await arm.call(MOVE, [0.1] * 6, 1.0, -1.0, 0.0, 0.0) == -5
    assert await arm.call(MOVE, [0.1] * 6, 1.0, 1.0, -0.1, 0.0) == -5
    assert await arm.call(MOVE, [0.1] * 6, 1.0, 1.0, 0.0, -2.0) == -5
    assert await safety(arm) == "Normal"


async def test_moves_queue_up_to_a_bound():
    server = await start_server(arm=dataclasses.replace(QUICK, move_queue_size=2))
    client = await RawClient.connect(server.port)
    try:
        await running(client)
        assert await client.call(MOVE, [0.3] * 6, 8.0, 2.0, 0.0, 0.0) == 0
        assert await client.call(MOVE, [0.0] * 6, 8.0, 2.0, 0.0, 0.0) == 0
        assert await client.call(MOVE, [0.2] * 6, 8.0, 2.0, 0.0, 0.0) == 2  # queue full: retry later
        assert await client.call("rob1.MotionControl.setServoModeSelect", 1) == -1  # not while moves are planned
        await steady(client)
        assert np.allclose(await client.call("rob1.RobotState.getJointPositions"), 0.0, atol=1e-12)
        assert server.state().counters["moves"] == 2
    finally:
        await client.close()
        await server.stop()


async def test_no_planned_moves_in_servo_mode(arm):
    assert await arm.call("rob1.MotionControl.setServoModeSelect", 1) == 0
    assert await arm.call(MOVE, [0.1] * 6, 1.0, 1.0, 0.0, 0.0) == -1


async def wait_moving(client: RawClient, speed: float) -> None:
    async def fast() -> bool:
        return np.max(np.abs(await client.call("rob1.RobotState.getJointSpeeds"))) > speed

    await wait_for(fast)


async def test_stop_joint_halts_and_drops_queued_moves(arm):
    assert await arm.call(MOVE, [2.5, 0, 0, 0, 0, 0], 8.0, 2.0, 0.0, 0.0) == 0
    assert await arm.call(MOVE, [0.0, 1.0, 0, 0, 0, 0], 8.0, 2.0, 0.0, 0.0) == 0
    await wait_moving(arm, 1.0)
    assert await arm.call("rob1.MotionControl.stopJoint", 0.0) == -5
    assert await arm.call("rob1.MotionControl.stopJoint", 10.0) == 0
    await steady(arm)
    q = await arm.call("rob1.RobotState.getJointPositions")
    assert 0.1 < q[0] < 2.3 and q[1] == 0.0  # stopped short, and the queued move never ran
    assert await arm.call("rob1.RobotState.getJointSpeeds") == [0.0] * 6


async def test_stop_move_keeps_queued_moves_unless_all_tasks(arm):
    assert await arm.call(MOVE, [2.5, 0, 0, 0, 0, 0], 8.0, 2.0, 0.0, 0.0) == 0
    assert await arm.call(MOVE, [0.0, 0.5, 0, 0, 0, 0], 8.0, 2.0, 0.0, 0.0) == 0
    await wait_moving(arm, 1.0)
    assert await arm.call("rob1.MotionControl.stopMove", True, False) == 0
    await steady(arm)
    q = await arm.call("rob1.RobotState.getJointPositions")
    assert q[0] == 0.0 and q[1] == pytest.approx(0.5)  # the second move ran after the stop


# ---- safety ----


async def test_move_beyond_the_limits_protective_stop_and_unlock(arm):
    assert await arm.call(MOVE, [0, 0, math.radians(176), 0, 0, 0], 1.0, 1.0, 0.0, 0.0) == -5
    assert await safety(arm) == "ProtectiveStop"
    assert await arm.call("rob1.RobotState.getRobotModeType") == "Running"  # still powered
    assert await arm.call("rob1.RobotState.isCollisionOccurred") is False
    assert await arm.call(MOVE, [0.1] * 6, 1.0, 1.0, 0.0, 0.0) == -1
    assert await arm.call("rob1.MotionControl.setServoModeSelect", 1) == -1
    assert await arm.call("rob1.RobotManage.setUnlockProtectiveStop") == 0
    assert await safety(arm) == "Normal"
    assert await arm.call("Sim.setJointPositions", [0, 0, 0, 0, 0, math.radians(170)]) == 0
    assert await arm.call(MOVE, [0, 0, 0, 0, 0, math.radians(175)], 8.0, 2.6, 0.0, 0.0) == 0  # the limit itself is fine
    await steady(arm)
    assert await safety(arm) == "Normal"


async def test_injected_protective_stop_ends_servo_mode(server, arm):
    assert await arm.call("rob1.MotionControl.setServoModeSelect", 1) == 0
    target = np.zeros(6)
    for _ in range(50):
        target[0] += 0.012  # 1.5 rad/s at 125 Hz
        assert await servo(arm, target) == 0
        await asyncio.sleep(PERIOD)
    assert await arm.call("Sim.triggerProtectiveStop") == 0
    assert await safety(arm) == "ProtectiveStop"
    assert await arm.call("rob1.RobotState.isCollisionOccurred") is True
    assert await arm.call("rob1.MotionControl.getServoModeSelect") == 0
    assert await servo(arm, target) == -1
    await steady(arm)
    q_stop = await arm.call("rob1.RobotState.getJointPositions")
    assert await arm.call("rob1.RobotManage.setUnlockProtectiveStop") == 0
    assert await safety(arm) == "Normal"
    assert await arm.call("rob1.RobotState.isCollisionOccurred") is False
    assert await arm.call("rob1.MotionControl.setServoModeSelect", 1) == 0
    assert await servo(arm, q_stop) == 0


async def test_emergency_stop_powers_off_until_released(arm):
    assert await arm.call(MOVE, [2.0, 0, 0, 0, 0, 0], 8.0, 2.0, 0.0, 0.0) == 0
    await wait_moving(arm, 0.5)
    assert await arm.call("Sim.triggerEmergencyStop") == 0
    assert await safety(arm) == "RobotEmergencyStop"

    async def powered_off() -> bool:
        return await arm.call("rob1.RobotState.getRobotModeType") == "PowerOff"

    await wait_for(powered_off)
    assert await arm.call("rob1.RobotState.getJointSpeeds") == [0.0] * 6
    assert (await arm.call("rob1.RobotState.getJointPositions"))[0] < 2.0
    assert await arm.call("rob1.RobotManage.poweron") == -1
    assert await arm.call("rob1.RobotManage.setUnlockProtectiveStop") == -1
    assert await arm.call("Sim.releaseEmergencyStop") == 0
    assert await safety(arm) == "Normal"
    await running(arm)
    assert await arm.call(MOVE, [0.0] * 6, 8.0, 2.0, 0.0, 0.0) == 0


# ---- the model and its integration steps alone (simulated time, no sockets) ----


def running_robot() -> SimRobot:
    robot = SimRobot("aubo_i3", 0.005, QUICK, clock=lambda: 0.0)
    assert robot.poweron() == 0
    while robot.mode is not RobotMode.Idle:
        robot.step()
    assert robot.startup() == 0
    while robot.mode is not RobotMode.Running:
        robot.step()
    return robot


def test_protective_stop_brakes_at_the_hard_rate():
    robot = running_robot()
    assert robot.set_servo_mode_select(1) == 0
    target, next_target = np.zeros(6), 0.0
    for cycle in range(200):  # 1.5 rad/s on joint 1, a target every 8 ms of simulated time
        if cycle * robot.dt >= next_target:
            target[0] += 0.012
            assert robot.servo_joint(target, 0.0, 0.0, PERIOD, LOOKAHEAD, GAIN) == 0
            next_target += PERIOD
        robot.step()
    speed, q_trigger = robot.qd[0], robot.q[0]
    assert speed == pytest.approx(1.5, abs=0.05)
    assert robot.trigger_protective_stop() == 0
    cycles = 0
    while not robot.steady:
        robot.step()
        cycles += 1
    hard = QUICK.hard_stop_acceleration
    assert robot.q[0] - q_trigger == pytest.approx(speed**2 / (2 * hard), abs=speed * robot.dt)
    assert cycles * robot.dt == pytest.approx(speed / hard, abs=robot.dt)


def test_an_abrupt_end_of_a_servo_stream_settles_on_its_last_target():
    robot = running_robot()
    assert robot.set_servo_mode_select(1) == 0
    target, next_target = np.zeros(6), 0.0
    for cycle in range(150):
        if cycle * robot.dt >= next_target:
            target[1] -= 0.016  # 2 rad/s, then nothing more
            assert robot.servo_joint(target, 0.0, 0.0, PERIOD, LOOKAHEAD, GAIN) == 0
            next_target += PERIOD
        robot.step()
    while not robot.steady:
        robot.step()
    assert robot.q[1] == pytest.approx(target[1], abs=1e-5)
    assert robot.safety is SafetyMode.Normal


def test_trapezoid_respects_limits_and_minimum_duration():
    start, goal = np.zeros(6), np.array([1.0, -2.0, 0.5, 0.0, 3.0, -0.1])
    vmax, amax = np.full(6, 1.5), np.full(6, 4.0)
    for min_duration in (0.0, 5.0):
        move = TrapezoidMove.plan(start, goal, vmax, amax, min_duration)
        if min_duration:
            assert move.duration == pytest.approx(min_duration)
        t = np.linspace(0.0, move.duration, 2001)
        q, qd = map(np.asarray, zip(*(move.sample(ti) for ti in t), strict=True))
        assert np.allclose(q[0], start) and np.allclose(q[-1], goal)
        assert np.all(np.abs(qd) <= vmax + 1e-9)
        assert np.all(np.abs(np.diff(qd, axis=0)) / (t[1] - t[0]) <= amax + 1e-6)
        assert np.allclose(np.gradient(q, t, axis=0), qd, atol=1e-2)
    assert TrapezoidMove.plan(start, start, vmax, amax, 0.0).sample(1.0)[0].tolist() == [0.0] * 6


def test_brake_and_track_steps_stay_within_limits():
    q, qd = np.zeros(6), np.full(6, 2.0)
    for _ in range(100):
        previous = qd
        q, qd = brake_step(q, qd, 20.0, 0.005)
        assert np.all(np.abs(previous - qd) <= 20.0 * 0.005 + 1e-12)
    assert not np.any(qd) and np.allclose(q, 0.1)  # v^2 / 2a
    q, qd, target = np.zeros(6), np.zeros(6), np.full(6, 0.5)
    for _ in range(400):
        previous = qd
        q, qd = track_step(q, qd, target, np.zeros(6), 0.008, VMAX, AMAX, 0.005)
        assert np.all(np.abs(qd - previous) <= AMAX * 0.005 + 1e-12) and np.all(np.abs(qd) <= VMAX)
        assert np.all(q <= target + 1e-3)  # the braking curve prevents overshoot
    assert np.allclose(q, target, atol=1e-6)
