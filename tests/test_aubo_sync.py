"""The blocking servo-thread client against the simulated ARCS controller over real sockets."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Iterator
from typing import NamedTuple

import numpy as np
import pytest

from harvestd.config import ArmConfig
from harvestd.drivers.aubo_rpc import AuboRpcClient
from harvestd.drivers.aubo_sync import AuboSyncClient
from harvestd.drivers.aubo_types import (
    AuboConnectionError,
    AuboProtocolError,
    AuboTimeoutError,
    InvalidArgumentError,
    MethodNotFoundError,
    NotInServoModeError,
    RobotMode,
    RobotNotRunningError,
    SafetyMode,
    ServoMode,
)
from sim_drivers.arcs import SimArcsThread, SimArmParams

HOME = np.radians(ArmConfig().home_deg)
SERVO_PERIOD = 0.008
STREAM_TICKS = 250
STREAM_OFFSET = np.array([-0.25, 0.2, 0.3, -0.4, 0.35, -0.5])


def stream_target(tick: int) -> np.ndarray:
    """A smooth 2 s move from HOME with zero speed at both ends."""
    return HOME + STREAM_OFFSET * (1.0 - math.cos(math.pi * tick / (STREAM_TICKS - 1))) / 2.0


class Sim(NamedTuple):
    thread: SimArcsThread
    host: str
    port: int


@pytest.fixture
def sim() -> Iterator[Sim]:
    thread = SimArcsThread(port=0, model="aubo_i3", arm=SimArmParams(poweron_s=0.02, brake_release_s=0.02))
    yield Sim(thread, *thread.start())
    thread.stop()


@pytest.fixture
def client(sim: Sim) -> Iterator[AuboSyncClient]:
    with AuboSyncClient(sim.host, sim.port, timeout=0.5) as connected:
        yield connected


@pytest.fixture
def running(client: AuboSyncClient) -> AuboSyncClient:
    """Powered up at HOME: set up with the asyncio client, as the daemon does before the servo thread starts."""

    async def bring_up() -> None:
        async with AuboRpcClient(client.host, client.port) as setup:
            await setup.power_up(timeout=5.0)
            assert await setup.call("Sim.setJointPositions", [HOME.tolist()]) == 0

    asyncio.run(bring_up())
    return client


def test_125_hz_servo_stream_is_accepted_and_tracked(sim, running):
    assert running.set_servo_mode(ServoMode.PLANNED) == 0
    start = time.monotonic()
    sent, lag = [], []
    for tick in range(STREAM_TICKS):
        time.sleep(max(0.0, start + tick * SERVO_PERIOD - time.monotonic()))
        q = stream_target(tick)
        assert running.servo_joint(q, t=SERVO_PERIOD) == 0
        sent.append(q)
        lag.append(float(np.max(np.abs(running.joint_positions() - q))))
    next_index, log = sim.thread.servo_log(0)
    assert next_index == STREAM_TICKS
    np.testing.assert_allclose(log[:, 1:], np.array(sent))  # every target accepted, in order, unchanged
    intervals = np.diff(log[:, 0])
    assert np.all(intervals > 0)
    assert log[-1, 0] - log[0, 0] >= (STREAM_TICKS - 1) * SERVO_PERIOD * 0.99
    assert max(lag) < 0.05  # the arm follows within a few ticks of a 0.4 rad/s stream
    for _ in range(100):
        if sim.thread.state().steady:
            break
        time.sleep(0.01)
    np.testing.assert_allclose(running.joint_positions(), sent[-1], atol=1e-4)
    assert running.health.timeouts == running.health.malformed == 0


def test_modes_and_the_stop(running):
    assert running.robot_mode() is RobotMode.RUNNING
    assert running.safety_mode() is SafetyMode.NORMAL
    np.testing.assert_allclose(running.joint_positions(), HOME)
    assert running.stop_joint(10.0) == 0


def test_servo_refusals_raise_their_errors(client):
    with pytest.raises(RobotNotRunningError):
        client.servo_joint(np.zeros(6))  # powered off


def test_servo_refusals_when_running(running):
    with pytest.raises(NotInServoModeError):
        running.servo_joint(HOME)
    running.set_servo_mode(ServoMode.PLANNED)
    with pytest.raises(InvalidArgumentError):
        running.servo_joint(HOME + np.radians([0, 0, 0, 0, 0, 16]))
    with pytest.raises(InvalidArgumentError):
        running.servo_joint(HOME, gain=250)
    with pytest.raises(InvalidArgumentError):
        running.set_servo_mode(7)
    with pytest.raises(MethodNotFoundError):
        running.call("rob1.MotionControl.servoCartesian", [])


def test_emergency_stop_is_seen_and_refuses_the_stream(running):
    running.set_servo_mode(ServoMode.PLANNED)
    assert running.servo_joint(HOME) == 0
    assert running.call("Sim.triggerEmergencyStop") == 0
    assert running.safety_mode() is SafetyMode.ROBOT_EMERGENCY_STOP
    with pytest.raises(RobotNotRunningError):
        running.servo_joint(HOME)


def test_closed_connection_is_a_connection_error_and_connect_starts_afresh(running):
    assert running.call("Sim.closeConnections") == 0
    with pytest.raises(AuboConnectionError):
        running.robot_mode()
    assert not running.is_connected
    running.connect()
    assert running.robot_mode() is RobotMode.RUNNING
    assert running.health.reconnects == 1


def test_reply_delay_is_a_timeout_and_the_late_reply_is_dropped(running):
    running.call("Sim.setReplyDelay", [0.1])
    with pytest.raises(AuboTimeoutError):
        running.call("rob1.RobotState.getRobotModeType", timeout=0.02)
    assert running.call("Sim.setReplyDelay", [0.0], timeout=1.0) == 0
    assert running.robot_mode() is RobotMode.RUNNING
    assert (running.health.timeouts, running.health.late_replies) == (1, 1)


@pytest.mark.parametrize("kind", ["wrong_id", "wrong_type", "huge", "nan", "garbage"])
def test_each_corrupted_reply_is_a_protocol_error(running, kind):
    running.call("Sim.setReplyCorruption", [kind, 1])
    with pytest.raises(AuboProtocolError):
        running.joint_positions()
    assert running.is_connected is (kind != "huge")  # an oversized message leaves no trustworthy stream
    running.connect()
    np.testing.assert_allclose(running.joint_positions(), HOME)
    assert running.health.malformed == 1
