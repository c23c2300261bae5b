"""The blocking servo-thread client against the simulated ARCS controller over real sockets.

Batches (`exchange`) are checked against a scripted TCP server on loopback that sees each read's requests
and decides what to answer and when: replies out of order, one missing, all late, a hostile id, the
connection closed half-way through.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple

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
    QueueFullWarning,
    RobotMode,
    RobotNotRunningError,
    SafetyMode,
    ServoMode,
)
from harvestd.drivers.json_stream import JsonStreamDecoder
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


# --- batches against a scripted controller ------------------------------------------------------------------

JOINTS = [0.1, -0.2, 0.3, -0.4, 0.5, -0.6]
WAIT_S = 10.0  # an upper bound for the scripted server's waits, never a timing assertion
ANSWERS = {"servoJoint": 0, "getJointPositions": JOINTS, "getSafetyModeType": "Normal", "getRobotModeType": "Running"}
Script = Callable[[list[dict[str, Any]], socket.socket], None]


def answer(request: dict[str, Any], **overrides: Any) -> bytes:
    """The well-formed reply to `request` (by the last part of its method name)."""
    result = ANSWERS[request["method"].rsplit(".", 1)[1]]
    return json.dumps({"jsonrpc": "2.0", "id": request["id"], "result": result, **overrides}).encode()


class ScriptedController:
    """A loopback TCP server that hands the requests of each read to `script(requests, connection)`.

    `reads` keeps the method names of every read, so a test can tell one write of a batch from several.
    """

    def __init__(self, script: Script) -> None:
        self.script = script
        self.reads: list[list[str]] = []
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        with contextlib.suppress(OSError):
            conn, _ = self._listener.accept()
            decoder = JsonStreamDecoder()
            with conn:
                while data := conn.recv(65536):
                    requests = decoder.feed(data)
                    self.reads.append([request["method"].rsplit(".", 1)[1] for request in requests])
                    self.script(requests, conn)

    def close(self) -> None:
        self._listener.close()
        self._thread.join(WAIT_S)


@pytest.fixture
def scripted() -> Iterator[Callable[[Script], ScriptedController]]:
    servers: list[ScriptedController] = []

    def make(script: Script) -> ScriptedController:
        servers.append(ScriptedController(script))
        return servers[-1]

    yield make
    for server in servers:
        server.close()


def tick_requests(client: AuboSyncClient) -> tuple[Any, Any, Any, Any]:
    """A poll tick's four calls, in the servo loop's order."""
    return (
        client.servo_joint_request(JOINTS),
        client.joint_positions_request(),
        client.safety_mode_request(),
        client.robot_mode_request(),
    )


def test_a_batch_goes_out_in_one_write_and_replies_in_any_order_find_their_calls(scripted):
    def reversed_replies(requests: list[dict[str, Any]], conn: socket.socket) -> None:
        conn.sendall(b"".join(answer(request) for request in reversed(requests)))

    server = scripted(reversed_replies)
    with AuboSyncClient("127.0.0.1", server.port, timeout=WAIT_S) as client:
        servo, joints, safety, robot = tick_requests(client)

        replies = client.exchange(servo, joints, safety, robot)

        assert server.reads == [["servoJoint", "getJointPositions", "getSafetyModeType", "getRobotModeType"]]
        assert replies[servo].result() == 0
        assert replies[joints].result().tolist() == JOINTS
        assert replies[safety].result() is SafetyMode.NORMAL
        assert replies[robot].result() is RobotMode.RUNNING
        assert all(replies[request].replied_at is not None for request in (servo, joints, safety, robot))
        assert client.robot_mode() is RobotMode.RUNNING  # single calls go on after a batch
        health = client.health
        assert (health.timeouts, health.late_replies, health.malformed) == (0, 0, 0)


def test_queue_full_stays_its_own_error_in_a_batch_and_the_read_back_is_answered(scripted):
    def queue_full(requests: list[dict[str, Any]], conn: socket.socket) -> None:
        conn.sendall(b"".join(answer(r, result=2) if "servoJoint" in r["method"] else answer(r) for r in requests))

    server = scripted(queue_full)
    with AuboSyncClient("127.0.0.1", server.port, timeout=WAIT_S) as client:
        servo, joints = client.servo_joint_request(JOINTS), client.joint_positions_request()
        replies = client.exchange(servo, joints)
        with pytest.raises(QueueFullWarning):
            replies[servo].result()
        assert replies[servo].replied_at is not None  # a reply came: the servo loop times it
        assert replies[joints].result().tolist() == JOINTS
        assert client.health.malformed == 0


def test_a_missing_reply_times_out_alone_and_counts_as_late_when_it_comes(scripted):
    release, late_sent = threading.Event(), threading.Event()

    def servo_reply_withheld(requests: list[dict[str, Any]], conn: socket.socket) -> None:
        first = requests[0]["id"] == 1
        servo = [r for r in requests if "servoJoint" in r["method"]]
        conn.sendall(b"".join(answer(r) for r in requests if not (first and r in servo)))
        if first:  # the first batch's servoJoint is answered only once its call has given up
            release.wait(WAIT_S)
            conn.sendall(answer(servo[0]))
            late_sent.set()

    server = scripted(servo_reply_withheld)
    with AuboSyncClient("127.0.0.1", server.port, timeout=0.5) as client:
        servo, joints = client.servo_joint_request(JOINTS), client.joint_positions_request()

        replies = client.exchange(servo, joints)

        with pytest.raises(AuboTimeoutError, match="servoJoint: no reply within 500 ms"):
            replies[servo].result()
        assert replies[servo].replied_at is None
        assert replies[joints].result().tolist() == JOINTS  # answered before the earlier call, and kept
        release.set()
        assert late_sent.wait(WAIT_S)
        client.timeout = WAIT_S
        assert client.joint_positions().tolist() == JOINTS  # the late reply is read first, and dropped
        health = client.health
        assert (health.timeouts, health.late_replies, health.malformed) == (1, 1, 0)


def test_a_batch_past_its_deadline_abandons_every_call_and_their_late_replies_are_dropped(scripted):
    release, late_sent = threading.Event(), threading.Event()

    def late_first_batch(requests: list[dict[str, Any]], conn: socket.socket) -> None:
        if requests[0]["id"] == 1:
            release.wait(WAIT_S)
        conn.sendall(b"".join(answer(request) for request in requests))
        late_sent.set()

    server = scripted(late_first_batch)
    with AuboSyncClient("127.0.0.1", server.port, timeout=0.2) as client:
        requests = tick_requests(client)

        replies = client.exchange(*requests)

        for request in requests:
            with pytest.raises(AuboTimeoutError, match=f"{request.method}: no reply within 200 ms"):
                replies[request].result()
        release.set()
        assert late_sent.wait(WAIT_S)
        client.timeout = WAIT_S
        assert client.safety_mode() is SafetyMode.NORMAL
        health = client.health
        assert (health.timeouts, health.late_replies, health.malformed) == (4, 4, 0)


def test_a_hostile_id_fails_every_waiting_call_of_the_batch_and_its_true_replies_then_count_late(scripted):
    def hostile_first(requests: list[dict[str, Any]], conn: socket.socket) -> None:
        hostile = answer(requests[0], id=99) if requests[0]["id"] == 1 else b""
        conn.sendall(hostile + b"".join(answer(request) for request in requests))

    server = scripted(hostile_first)
    with AuboSyncClient("127.0.0.1", server.port, timeout=WAIT_S) as client:
        servo, joints = client.servo_joint_request(JOINTS), client.joint_positions_request()

        replies = client.exchange(servo, joints)

        for request in (servo, joints):
            with pytest.raises(AuboProtocolError, match=f"{request.method}: .*no call is waiting for: 99"):
                replies[request].result()
        assert client.is_connected
        assert client.joint_positions().tolist() == JOINTS
        health = client.health
        assert (health.timeouts, health.late_replies, health.malformed) == (0, 2, 1)


def test_a_connection_closed_mid_batch_keeps_the_replies_that_came_and_fails_the_rest(scripted):
    def answer_one_then_close(requests: list[dict[str, Any]], conn: socket.socket) -> None:
        conn.sendall(answer(requests[0]))
        conn.shutdown(socket.SHUT_RDWR)

    server = scripted(answer_one_then_close)
    with AuboSyncClient("127.0.0.1", server.port, timeout=WAIT_S) as client:
        servo, joints, safety, robot = tick_requests(client)

        replies = client.exchange(servo, joints, safety, robot)

        assert replies[servo].result() == 0
        for request in (joints, safety, robot):
            with pytest.raises(AuboConnectionError, match=f"{request.method}: .*closed the connection"):
                replies[request].result()
        assert not client.is_connected
        replies = client.exchange(servo)  # nothing is sent without a connection, and nothing raises
        with pytest.raises(AuboConnectionError, match="servoJoint: not connected"):
            replies[servo].result()


def test_a_batch_refuses_the_same_request_twice_and_bad_arguments_before_sending(scripted):
    server = scripted(lambda requests, conn: conn.sendall(b"".join(answer(r) for r in requests)))
    with AuboSyncClient("127.0.0.1", server.port, timeout=WAIT_S) as client:
        joints = client.joint_positions_request()
        with pytest.raises(ValueError, match="the same request twice"):
            client.exchange(joints, joints)
        with pytest.raises(ValueError, match="non-finite"):
            client.servo_joint_request([0.0, 0.0, float("nan"), 0.0, 0.0, 0.0])
        assert client.exchange(joints)[joints].result().tolist() == JOINTS
        assert server.reads == [["getJointPositions"]]
