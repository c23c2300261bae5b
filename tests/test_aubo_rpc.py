"""The asyncio arm driver against the simulated ARCS controller over real sockets.

Power-up, homing, every typed call, every return-code path, each fault the simulator injects, and a
2-second 125 Hz servo stream whose arrival the simulator's servo log confirms.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Iterator

import numpy as np
import pytest

from harvestd.config import ArmConfig
from harvestd.drivers.aubo_rpc import AuboRpcClient
from harvestd.drivers.aubo_types import (
    AuboConnectionError,
    AuboProtocolError,
    AuboStateError,
    AuboTimeoutError,
    InvalidArgumentError,
    InvalidParamsError,
    MethodNotFoundError,
    NotInServoModeError,
    QueueFullWarning,
    RobotMode,
    RobotNotRunningError,
    SafetyMode,
    ServoMode,
)
from sim_drivers.arcs import SimArcsThread, SimArmParams

HOME = np.radians(ArmConfig().home_deg)
FAST_POWER = SimArmParams(poweron_s=0.02, brake_release_s=0.02, poweroff_s=0.02)
SERVO_PERIOD = 0.008
# A smooth 2 s move from HOME: zero speed at both ends, 0.2 rad/s at most.
STREAM_TICKS = 250
STREAM_OFFSET = np.array([0.3, -0.2, 0.25, 0.4, -0.3, 0.5])


def stream_target(tick: int) -> np.ndarray:
    return HOME + STREAM_OFFSET * (1.0 - math.cos(math.pi * tick / (STREAM_TICKS - 1))) / 2.0


@pytest.fixture
def sim_params() -> SimArmParams:
    return FAST_POWER


@pytest.fixture
def sim(sim_params: SimArmParams) -> Iterator[tuple[str, int]]:
    thread = SimArcsThread(port=0, model="aubo_i3", arm=sim_params)
    address = thread.start()
    yield address
    thread.stop()


@pytest.fixture
async def client(sim: tuple[str, int]) -> AsyncIterator[AuboRpcClient]:
    host, port = sim
    async with AuboRpcClient(host, port, call_timeout=0.5, backoff_min=0.01, backoff_max=0.1) as connected:
        yield connected


@pytest.fixture
async def running(client: AuboRpcClient) -> AuboRpcClient:
    """Powered up, at HOME (placed there by the simulator: homing itself has its own test)."""
    await client.power_up(timeout=5.0)
    assert await sim_call(client, "setJointPositions", HOME.tolist()) == 0
    return client


async def sim_call(client: AuboRpcClient, method: str, *params: object) -> object:
    return await client.call(f"Sim.{method}", list(params), timeout=2.0)


async def servo_log(client: AuboRpcClient) -> np.ndarray:
    """Every accepted servo target `[t_arrival, q1..q6]`, paged through `Sim.getServoLog`."""
    rows: list[list[float]] = []
    start = 0
    while True:
        page = await sim_call(client, "getServoLog", start)
        assert isinstance(page, dict)
        rows += page["entries"]
        if page["next"] == start:
            return np.array(rows).reshape(-1, 7)
        start = page["next"]


# --- bring-up and typed calls -------------------------------------------------------------------------------


@pytest.mark.parametrize("sim_params", [SimArmParams()])
async def test_power_up_goes_through_idle_to_running(client):
    assert await client.robot_mode() is RobotMode.POWER_OFF
    modes = await client.power_up(timeout=5.0)
    assert modes[0] is RobotMode.POWER_OFF
    assert modes[-1] is RobotMode.RUNNING
    assert modes.index(RobotMode.IDLE) < modes.index(RobotMode.BRAKE_RELEASING)
    assert await client.power_up() == (RobotMode.RUNNING,)  # already up: nothing is sent


@pytest.mark.parametrize("sim_params", [SimArmParams(poweron_s=30.0)])
async def test_power_up_that_never_reaches_idle_names_the_mode_it_is_stuck_in(client):
    with pytest.raises(AuboStateError, match="stuck in mode PowerOn"):
        await client.power_up(timeout=0.2)


async def test_home_moves_the_arm_there_and_it_stays_steady(client):
    await client.power_up(timeout=5.0)
    np.testing.assert_allclose(await client.joint_positions(), 0.0)
    await client.set_servo_mode(ServoMode.PLANNED)
    seconds = await client.home(HOME, speed=3.0, acceleration=10.0)
    assert seconds > 0.5  # 105 degrees of joint 3 at 3 rad/s at most
    assert await client.servo_mode() == ServoMode.OFF
    np.testing.assert_allclose(await client.joint_positions(), HOME, atol=1e-3)
    assert await client.is_steady()
    np.testing.assert_allclose(await client.joint_speeds(), 0.0, atol=1e-9)
    target = HOME + np.array([0.2, 0.1, -0.1, 0.3, 0.2, -0.4])
    await client.move_joint_and_wait(target, 5.0, 2.0, timeout=5.0)
    np.testing.assert_allclose(await client.joint_positions(), target, atol=1e-3)


async def test_typed_getters_return_checked_values(client):
    assert await client.robot_names() == ("rob1",)
    assert await client.safety_mode() is SafetyMode.NORMAL
    pose = await client.tcp_pose()
    assert pose.shape == (6,)
    # At q = 0 the flange is at (0, -(d2 + d6), d1 + a2 + a3 + d5) (docs/formats.md, aubo_i3).
    np.testing.assert_allclose(pose[:3], [0.0, -(0.119 + 0.094), 0.157 + 0.266 + 0.2565 + 0.1025], atol=1e-9)
    np.testing.assert_allclose(await client.joint_max_speeds(), ArmConfig().joint_max_speed)
    np.testing.assert_allclose(await client.joint_max_accelerations(), ArmConfig().joint_max_acceleration)
    assert await client.is_collision_occurred() is False
    assert await client.servo_mode() == ServoMode.OFF


async def test_kinematics_param_nominal_is_the_dh_table_and_real_is_close_to_it(client):
    nominal = await client.kinematics_param(False)
    assert nominal.a == pytest.approx((0, 0, 0.266, 0.2565, 0, 0))
    assert nominal.d == pytest.approx((0.157, 0.119, 0, 0, 0.1025, 0.094))
    pi = math.pi
    assert nominal.alpha == pytest.approx((0, -pi / 2, pi, pi, -pi / 2, pi / 2))
    assert nominal.theta == pytest.approx((pi, -pi / 2, 0, -pi / 2, 0, 0))
    calibrated = await client.kinematics_param(True)
    assert calibrated != nominal
    np.testing.assert_allclose(calibrated.d, nominal.d, atol=2e-3)


async def test_a_move_that_does_not_arrive_in_time_is_stopped(running):
    far = HOME + np.array([1.5, 0, 0, 0, 0, 0])
    with pytest.raises(AuboStateError, match=r"within 0\.2 s"):
        await running.move_joint_and_wait(far, 2.0, 0.5, timeout=0.2)
    for _ in range(50):  # braking takes a few cycles; the 3 s move itself would still be under way
        if await running.is_steady():
            break
        await asyncio.sleep(0.01)
    assert await running.is_steady()
    assert 0.0 < (await running.joint_positions())[0] - HOME[0] < 0.3


async def test_tool_outputs_switch(running):
    assert await running.set_tool_digital_output(1, True) == 0
    assert await running.tool_digital_output(1) is True
    assert await running.tool_digital_output(0) is False
    assert await running.set_tool_digital_output(1, False) == 0
    assert await running.tool_digital_output(1) is False


# --- return codes ----------------------------------------------------------------------------------------------


async def test_motion_before_power_up_is_not_running_error(client):
    with pytest.raises(RobotNotRunningError) as caught:
        await client.move_joint(HOME, 1.0, 1.0)
    assert (caught.value.code, caught.value.method) == (-1, "rob1.MotionControl.moveJoint")


async def test_invalid_arguments_are_invalid_argument_errors(running):
    with pytest.raises(InvalidArgumentError, match="moveJoint returned -5"):
        await running.move_joint(HOME, -1.0, 1.0)
    with pytest.raises(InvalidArgumentError):
        await running.set_tool_digital_output(99, True)
    with pytest.raises(InvalidArgumentError):
        await running.tool_digital_output(99)  # -5 where a boolean was expected
    await running.set_servo_mode(ServoMode.PLANNED)
    with pytest.raises(InvalidArgumentError):
        await running.servo_joint(HOME, lookahead_time=0.5)
    with pytest.raises(InvalidArgumentError):
        await running.servo_joint(HOME + np.radians([20, 0, 0, 0, 0, 0]))  # a jump over 15 degrees


async def test_servo_target_outside_servo_mode_is_not_in_servo_mode_error(running):
    with pytest.raises(NotInServoModeError) as caught:
        await running.servo_joint(HOME)
    assert caught.value.code == -13


async def test_unknown_method_and_wrong_params_are_rpc_errors(client):
    with pytest.raises(MethodNotFoundError) as caught:
        await client.call("rob1.RobotState.getNothing")
    assert caught.value.code == -32601
    with pytest.raises(InvalidParamsError) as wrong:
        await client.call("rob1.MotionControl.moveJoint", [[0, 0, 0], 1, 1, 0, 0])
    assert wrong.value.code == -32602


async def test_queue_full_warning_without_retries_and_success_with_them(running):
    targets = [HOME + 0.2 * (i % 2) for i in range(1, 13)]  # 0.4 s each at 0.5 rad/s
    with pytest.raises(QueueFullWarning) as caught:
        for q in targets:
            await running.move_joint(q, 10.0, 0.5, queue_full_retries=0)
    assert caught.value.code == 2
    assert await running.move_joint(HOME, 10.0, 3.0, queue_full_retries=20) == 0  # accepted once one is done
    assert await running.stop_move() == 0


# --- the servo stream ----------------------------------------------------------------------------------------


async def test_125_hz_servo_stream_is_accepted_and_tracked(running):
    assert await running.set_servo_mode(ServoMode.PLANNED) == 0
    loop = asyncio.get_running_loop()
    start = loop.time()
    sent = []
    for tick in range(STREAM_TICKS):
        await asyncio.sleep(max(0.0, start + tick * SERVO_PERIOD - loop.time()))
        q = stream_target(tick)
        assert await running.servo_joint(q, t=SERVO_PERIOD) == 0
        sent.append(q)
    log = await servo_log(running)
    assert log.shape == (STREAM_TICKS, 7)
    np.testing.assert_allclose(log[:, 1:], np.array(sent))  # every target arrived, in order, unchanged
    intervals = np.diff(log[:, 0])
    assert np.all(intervals > 0)
    assert log[-1, 0] - log[0, 0] >= (STREAM_TICKS - 1) * SERVO_PERIOD * 0.99  # paced, not bunched up
    for _ in range(100):
        if await running.is_steady():
            break
        await asyncio.sleep(0.01)
    np.testing.assert_allclose(await running.joint_positions(), sent[-1], atol=1e-4)


# --- injected faults -----------------------------------------------------------------------------------------


async def test_closed_connections_fail_the_next_call_then_the_client_reconnects(running):
    assert await sim_call(running, "closeConnections") == 0
    with pytest.raises(AuboConnectionError):
        for _ in range(50):  # until the client notices the close
            await running.robot_mode()
            await asyncio.sleep(0.01)
    await running.wait_connected(2.0)
    assert await running.robot_mode() is RobotMode.RUNNING
    assert running.health.reconnects == 1
    assert running.health.connected


async def test_reply_delay_past_the_timeout_is_a_timeout_and_the_connection_stays_usable(running):
    await sim_call(running, "setReplyDelay", 0.3)
    with pytest.raises(AuboTimeoutError):
        await running.call("rob1.RobotState.getRobotModeType", timeout=0.1)
    assert await sim_call(running, "setReplyDelay", 0.0) == 0  # itself delayed, within its 2 s
    assert await running.robot_mode() is RobotMode.RUNNING
    health = running.health
    assert (health.timeouts, health.late_replies, health.reconnects, health.malformed) == (1, 1, 0, 0)


async def test_stall_times_calls_out_then_the_controller_answers_again(running):
    await sim_call(running, "stall", 0.4)
    with pytest.raises(AuboTimeoutError):
        await running.call("rob1.RobotState.getSafetyModeType", timeout=0.1)
    assert running.health.last_reply_age_s is not None
    await asyncio.sleep(0.4)
    assert await running.safety_mode() is SafetyMode.NORMAL
    assert running.health.reconnects == 0
    assert running.health.late_replies == 1  # the stalled request was answered after all, and dropped


async def test_dropped_replies_are_timeouts_and_every_other_call_succeeds(running):
    await sim_call(running, "setDropFraction", 0.3, 7)
    ok = timeouts = 0
    for _ in range(60):
        try:
            await running.call("rob1.RobotState.getJointPositions", timeout=0.05)
            ok += 1
        except AuboTimeoutError:
            timeouts += 1
    while True:  # the call that ends the drops can itself be dropped
        try:
            await running.call("Sim.setDropFraction", [0.0, 0], timeout=0.5)
            break
        except AuboTimeoutError:
            timeouts += 1
    state = await sim_call(running, "getState")
    assert isinstance(state, dict)
    dropped = state["counters"]["replies_dropped"]
    assert ok > 0 and dropped > 0
    # Every timeout is a dropped reply, or a slow one that came later (replies come in order, so by now).
    health = running.health
    assert health.timeouts == timeouts == dropped + health.late_replies
    assert health.malformed == 0


async def test_protective_stop_is_seen_refuses_motion_until_unlocked(running):
    assert await sim_call(running, "triggerProtectiveStop") == 0
    assert await running.safety_mode() is SafetyMode.PROTECTIVE_STOP
    assert await running.is_collision_occurred() is True
    with pytest.raises(RobotNotRunningError):
        await running.move_joint(HOME + 0.1, 1.0, 1.0)
    with pytest.raises(AuboStateError, match="ProtectiveStop"):
        await running.home(HOME, speed=1.0, acceleration=2.0)
    assert await running.unlock_protective_stop() == 0
    assert await running.safety_mode() is SafetyMode.NORMAL
    await running.move_joint_and_wait(HOME + 0.1, 5.0, 2.0, timeout=5.0)


async def test_emergency_stop_powers_off_and_blocks_power_up_until_released(running):
    assert await sim_call(running, "triggerEmergencyStop") == 0
    assert await running.safety_mode() is SafetyMode.ROBOT_EMERGENCY_STOP
    with pytest.raises(RobotNotRunningError):
        await running.power_on()
    with pytest.raises(AuboStateError, match="RobotEmergencyStop"):
        await running.power_up(timeout=1.0)
    await sim_call(running, "releaseEmergencyStop")
    assert (await running.power_up(timeout=5.0))[-1] is RobotMode.RUNNING


async def test_stop_move_interrupts_a_long_move(running):
    await running.move_joint(HOME + np.array([1.0, 0, 0, 0, 0, 0]), 1.0, 0.5)
    await asyncio.sleep(0.2)
    assert not await running.is_steady()
    assert await running.stop_move(quick=True, all_tasks=True) == 0
    for _ in range(100):
        if await running.is_steady():
            break
        await asyncio.sleep(0.01)
    q = await running.joint_positions()
    assert 0.0 < q[0] - HOME[0] < 0.5


@pytest.mark.parametrize("kind", ["wrong_id", "wrong_type", "huge", "nan", "garbage"])
async def test_each_corrupted_reply_is_a_protocol_error_and_the_client_recovers(running, kind):
    await sim_call(running, "setReplyCorruption", kind, 1)
    with pytest.raises(AuboProtocolError):
        await running.joint_positions()
    await running.wait_connected(2.0)  # "huge" drops the connection; the others keep it
    np.testing.assert_allclose(await running.joint_positions(), HOME, atol=1e-6)
    health = running.health
    assert health.malformed == 1
    assert health.reconnects == (1 if kind == "huge" else 0)
