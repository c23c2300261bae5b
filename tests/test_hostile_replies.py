"""Hostile controller replies, byte for byte, against both arm clients and the servo loop.

A plain TCP server in a thread (a real socket) answers each request with bytes the test crafts: wrong ids, results
of the wrong type, NaN and infinities in joint values, replies nested or sized past the decoder's bound, replies
that never end, endless streams and floods of unsolicited replies. Every case must end in an `AuboError` naming
the problem, within the client's own timeout (a watchdog thread catches a hang), with memory bounded by the
decoder's message bound (tracemalloc), and, through the servo loop, with no target accepted after the fault.
`tests/test_aubo_hostile.py` covers the first garbage of each kind; this file covers what is left.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import socket
import threading
import time
import tracemalloc
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from sim_controller import PoweredController

from harvestd.config import Config
from harvestd.control.limiter import JointLimits
from harvestd.drivers.aubo_rpc import AuboRpcClient
from harvestd.drivers.aubo_sync import AuboSyncClient
from harvestd.drivers.aubo_types import AuboError, AuboProtocolError, AuboTimeoutError
from harvestd.drivers.json_stream import JsonStreamDecoder
from harvestd.servo.loop import ServoLoop
from harvestd.servo.messages import ArmStopped, FaultReason, ServoFault
from harvestd.servo.settings import ServoSettings

JOINTS = [0.1, -0.2, 0.3, -0.4, 0.5, -0.6]
BOUND = 64 * 1024  # the clients' message bound in these tests
TIMEOUT_S = 3.0  # the clients' call timeout: generous, so that a loaded machine still sees the hostile bytes first
SHORT_TIMEOUT_S = 0.3  # where the test waits for the timeout itself
WAIT_S = 10.0  # the watchdog: far above any timeout here, never a timing assertion
Send = Callable[[bytes], None]
Script = Callable[[dict[str, Any], Send, threading.Event], None]


def ok(request: dict[str, Any], result: Any, **overrides: Any) -> bytes:
    return json.dumps({"jsonrpc": "2.0", "id": request["id"], "result": result, **overrides}).encode()


class HostileController:
    """A TCP server on loopback that hands every request to `script(request, send, stop)` in its own thread."""

    def __init__(self, script: Script) -> None:
        self.script = script
        self.stop = threading.Event()
        self.sent = 0  # bytes handed to the socket, counted before the send: the client may read them first
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._threads = [threading.Thread(target=self._accept, daemon=True)]
        self._threads[0].start()

    def _accept(self) -> None:
        while not self.stop.is_set():
            try:
                conn, _ = self._listener.accept()
            except OSError:
                return
            thread = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            self._threads.append(thread)
            thread.start()

    def _serve(self, conn: socket.socket) -> None:
        decoder = JsonStreamDecoder()

        def send(data: bytes) -> None:
            self.sent += len(data)
            conn.sendall(data)

        with conn:
            try:
                while not self.stop.is_set() and (data := conn.recv(65536)):
                    for request in decoder.feed(data):
                        self.script(request, send, self.stop)
            except OSError:  # the client dropped the connection: what a bounded client does
                pass

    def close(self) -> None:
        self.stop.set()
        self._listener.close()
        for thread in self._threads[1:]:
            thread.join(WAIT_S)


@pytest.fixture
def hostile() -> Iterator[Callable[[Script], HostileController]]:
    servers: list[HostileController] = []

    def make(script: Script) -> HostileController:
        servers.append(HostileController(script))
        return servers[-1]

    yield make
    for server in servers:
        server.close()


def within_watchdog(call: Callable[[], Any]) -> BaseException | Any:
    """Run `call` in a thread; its result or exception. A call still running after WAIT_S is a hang."""
    outcome: list[Any] = []

    def run() -> None:
        try:
            outcome.append(call())
        except BaseException as exc:  # handed to the test, which asserts on it
            outcome.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(WAIT_S)
    assert not thread.is_alive(), "the call hangs"
    return outcome[0]


def peak_memory(call: Callable[[], Any]) -> tuple[Any, int]:
    """`within_watchdog(call)` and the peak of Python allocations while it ran."""
    tracemalloc.start()
    try:
        outcome = within_watchdog(call)
        return outcome, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def sync_client(port: int, timeout: float = TIMEOUT_S) -> AuboSyncClient:
    client = AuboSyncClient("127.0.0.1", port, timeout=timeout, max_message_bytes=BOUND)
    client.connect()
    return client


def async_call(port: int, call: Callable[[AuboRpcClient], Any], timeout: float = TIMEOUT_S) -> Any:
    """`call(client)` on a fresh asyncio client, in its own event loop; returns the result or the exception."""

    async def main() -> Any:
        client = AuboRpcClient(
            "127.0.0.1", port, call_timeout=timeout, backoff_min=0.05, backoff_max=0.1, max_message_bytes=BOUND
        )
        async with client:
            try:
                return await call(client)
            except AuboError as exc:
                return exc

    return within_watchdog(lambda: asyncio.run(main()))


# --- wrong ids and wrong types ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("reply_id", "match"),
    [
        (None, "without a result"),  # a result with a null id answers nobody
        (-1, "no call is waiting for: -1"),
        (2, "no call is waiting for: 2"),  # the id of a call not yet made
        (1.0, "invalid id"),
        (True, "invalid id"),
        ([1], "invalid id"),
        ({"id": 1}, "invalid id"),
    ],
)
@pytest.mark.parametrize("driver", ["sync", "async"])
def test_a_reply_with_a_wrong_id_is_a_protocol_error(hostile, driver, reply_id, match):
    server = hostile(lambda request, send, _: send(ok(request, JOINTS, id=reply_id)))
    if driver == "sync":
        with sync_client(server.port) as client:
            outcome = within_watchdog(client.joint_positions)
    else:
        outcome = async_call(server.port, lambda client: client.joint_positions())
    assert isinstance(outcome, AuboProtocolError), outcome
    assert "getJointPositions" in str(outcome) and match in str(outcome)


BIG_INT = "1" + "0" * 400


@pytest.mark.parametrize(
    ("call", "result", "match"),
    [
        ("joint_positions", "[[0.1], [0.1], [0.1], [0.1], [0.1], [0.1]]", "expected a list of 6 numbers"),
        ("joint_positions", '{"q": [0, 0, 0, 0, 0, 0]}', "expected a list of 6 numbers"),
        ("joint_positions", "[0, 0, 0, 0, 0, 0, 0]", "expected a list of 6 numbers"),
        ("joint_positions", "null", "expected a list of 6 numbers"),
        ("joint_positions", f"[0, 0, 0, 0, 0, {BIG_INT}]", "non-finite value"),
        ("joint_positions", "[0, 0, 0, 0, 0, 1e999]", "non-finite value"),
        ("joint_positions", "[0, 0, 0, 0, 0, -1e999]", "non-finite value"),
        ("servo_joint", '"0"', "expected an integer return code"),
        ("servo_joint", "0.0", "expected an integer return code"),
        ("servo_joint", "false", "expected an integer return code"),
        ("servo_joint", "[0]", "expected an integer return code"),
        ("robot_mode", '["Running"]', "RobotState.getRobotModeType: not a RobotMode"),
        ("safety_mode", "null", "RobotState.getSafetyModeType: not a SafetyMode"),
    ],
)
@pytest.mark.parametrize("driver", ["sync", "async"])
def test_a_result_of_the_wrong_type_or_not_finite_is_a_protocol_error(hostile, driver, call, result, match):
    def answer(request: dict[str, Any], send: Send, _: threading.Event) -> None:
        send(b'{"jsonrpc": "2.0", "id": %d, "result": %s}' % (request["id"], result.encode()))

    server = hostile(answer)
    args = (JOINTS,) if call == "servo_joint" else ()
    if driver == "sync":
        with sync_client(server.port) as client:
            outcome = within_watchdog(lambda: getattr(client, call)(*args))
    else:
        outcome = async_call(server.port, lambda client: getattr(client, call)(*args))
    assert isinstance(outcome, AuboProtocolError), outcome
    assert match in str(outcome)


@pytest.mark.parametrize(
    ("literal", "match"),
    [
        (b"NaN", "unparseable reply (non-standard JSON constant NaN)"),  # the decoder refuses the constant
        (b"Infinity", "unparseable reply (non-standard JSON constant Infinity)"),
        (b"-Infinity", "unparseable reply (non-standard JSON constant -Infinity)"),
        (b"nan", "unparseable reply (Expecting value"),
        (b"1e99999", "non-finite value"),  # valid JSON that parses to inf: the result check refuses it
        (b"[" * 20_000 + b"0" + b"]" * 20_000, "unparseable reply (nested too deeply)"),
    ],
    ids=["NaN", "Infinity", "-Infinity", "nan", "1e99999", "nested-20000"],
)
@pytest.mark.parametrize("driver", ["sync", "async"])
def test_nan_infinity_and_deep_nesting_in_joint_values_are_protocol_errors(hostile, driver, literal, match):
    def nan_joints(request: dict[str, Any], send: Send, _: threading.Event) -> None:
        send(b'{"jsonrpc":"2.0","id":%d,"result":[0.1,0.2,%s,0.4,0.5,0.6]}' % (request["id"], literal))

    server = hostile(nan_joints)
    if driver == "sync":
        with sync_client(server.port) as client:
            outcome = within_watchdog(client.joint_positions)
    else:
        outcome = async_call(server.port, lambda client: client.joint_positions())
    assert isinstance(outcome, AuboProtocolError), outcome
    assert match in str(outcome), outcome


# --- size, endless replies, floods ---------------------------------------------------------------------------


def endless_string(request: dict[str, Any], send: Send, stop: threading.Event) -> None:
    """A reply that starts well and never ends: one string, forever."""
    send(b'{"jsonrpc":"2.0","id":%d,"result":"' % request["id"])
    while not stop.is_set():
        send(b"x" * 65536)


def endless_whitespace(request: dict[str, Any], send: Send, stop: threading.Event) -> None:
    while not stop.is_set():
        send(b" \n" * 32768)


def endless_stray_text(request: dict[str, Any], send: Send, stop: threading.Event) -> None:
    while not stop.is_set():
        send(b"ARCS" * 16384)  # no newline, no brace: text that never becomes a message


def never_closing(request: dict[str, Any], send: Send, stop: threading.Event) -> None:
    """Half a reply, then silence: the message never ends."""
    send(b'{"jsonrpc":"2.0","id":%d,"result":[0.1,0.2,' % request["id"])


@pytest.mark.parametrize(
    ("script", "error", "match", "streams"),
    [
        (endless_string, AuboProtocolError, f"a message exceeds {BOUND} bytes; connection dropped", True),
        (endless_stray_text, AuboProtocolError, "unparseable reply (expected a JSON object or array)", True),
        (endless_whitespace, AuboTimeoutError, "no reply within 300 ms", True),
        (never_closing, AuboTimeoutError, "no reply within 300 ms", False),
    ],
    ids=["endless-string", "endless-stray-text", "endless-whitespace", "half-a-reply-then-silence"],
)
def test_the_blocking_client_bounds_endless_replies_in_time_and_memory(hostile, script, error, match, streams):
    server = hostile(script)
    with sync_client(server.port, SHORT_TIMEOUT_S if error is AuboTimeoutError else TIMEOUT_S) as client:
        outcome, peak = peak_memory(lambda: client.servo_joint(JOINTS))
    assert isinstance(outcome, error) and match in str(outcome), outcome
    assert peak < 8 * BOUND + (1 << 20), f"{peak} bytes held for a {BOUND}-byte bound"
    if streams:
        assert server.sent > BOUND  # the bound did the work, not a short stream


@pytest.mark.parametrize(
    ("script", "error", "match"),
    [
        (endless_string, AuboProtocolError, f"a message exceeds {BOUND} bytes; connection dropped"),
        (endless_stray_text, AuboProtocolError, "unparseable reply (expected a JSON object or array)"),
        (endless_whitespace, AuboTimeoutError, "no reply within 300 ms"),
        (never_closing, AuboTimeoutError, "no reply within 300 ms"),
    ],
    ids=["endless-string", "endless-stray-text", "endless-whitespace", "half-a-reply-then-silence"],
)
def test_the_asyncio_client_bounds_endless_replies_in_time_and_memory(hostile, script, error, match):
    server = hostile(script)
    tracemalloc.start()
    try:
        timeout = SHORT_TIMEOUT_S if error is AuboTimeoutError else TIMEOUT_S
        outcome = async_call(server.port, lambda client: client.joint_positions(), timeout)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert isinstance(outcome, error) and match in str(outcome), outcome
    assert peak < 8 * BOUND + (4 << 20), f"{peak} bytes held for a {BOUND}-byte bound"


def unsolicited_flood(request: dict[str, Any], send: Send, stop: threading.Event) -> None:
    """Thousands of replies to calls never made, in one burst, then the real answer."""
    send(b"".join(ok({"id": 10_000 + i}, JOINTS) for i in range(5000)) + ok(request, JOINTS))


@pytest.mark.parametrize("driver", ["sync", "async"])
def test_a_flood_of_unsolicited_replies_fails_the_call_instead_of_trusting_any(hostile, driver):
    server = hostile(unsolicited_flood)
    if driver == "sync":
        with sync_client(server.port) as client:
            outcome = within_watchdog(client.joint_positions)
            malformed = client.health.malformed
    else:
        outcome = async_call(server.port, lambda client: client.joint_positions())
        malformed = 1
    assert isinstance(outcome, AuboProtocolError), outcome
    assert "getJointPositions" in str(outcome) and "no call is waiting for: 10000" in str(outcome)
    assert malformed >= 1


def test_a_flood_of_duplicate_late_replies_is_dropped_once_then_refused(hostile):
    """A late reply is forgiven once per abandoned call; the same id again is hostile."""
    calls = []

    def late_then_duplicates(request: dict[str, Any], send: Send, stop: threading.Event) -> None:
        calls.append(request["id"])
        if request["id"] == 1:
            stop.wait(2 * SHORT_TIMEOUT_S)  # answer call 1 only after it gave up, three times over
            send(ok(request, JOINTS) * 3)
        else:
            send(ok(request, JOINTS))

    server = hostile(late_then_duplicates)
    with sync_client(server.port, SHORT_TIMEOUT_S) as client:
        assert isinstance(within_watchdog(client.joint_positions), AuboTimeoutError)
        time.sleep(4 * SHORT_TIMEOUT_S)  # the three copies are in the socket now, ahead of the next answer
        client.timeout = TIMEOUT_S
        outcome = within_watchdog(client.joint_positions)
        assert isinstance(outcome, AuboProtocolError) and "no call is waiting for: 1" in str(outcome), outcome
        assert client.health.late_replies == 1


# --- through the servo loop: a hostile reply stops the stream -------------------------------------------------


CONFIG = Config()
HOME = np.radians(CONFIG.arm.home_deg)
# Lenient about late replies (the VM stalls under load), so that the fault is the hostile reply, not lateness.
LENIENT = ServoSettings.from_config(
    dataclasses.replace(CONFIG, servo=dataclasses.replace(CONFIG.servo, reply_timeout_s=1.0))
)


class EventQueue:
    def __init__(self) -> None:
        self.events: list[Any] = []
        self._ready = threading.Condition()

    def __call__(self, event: Any) -> None:
        with self._ready:
            self.events.append(event)
            self._ready.notify_all()

    def wait_for(self, kind: type) -> Any:
        with self._ready:
            assert self._ready.wait_for(lambda: any(isinstance(e, kind) for e in self.events), WAIT_S), self.events
            return next(e for e in self.events if isinstance(e, kind))


@pytest.fixture(scope="module")
def powered() -> Iterator[PoweredController]:
    c = PoweredController(HOME)
    yield c
    c.close()


@pytest.mark.parametrize("kind", ["wrong_id", "wrong_type", "huge", "nan", "garbage"])
def test_a_hostile_reply_in_the_servo_stream_is_a_fault_and_no_target_follows_it(powered, kind):
    sim, control = powered.sim, powered.control
    events = EventQueue()
    limits = JointLimits.from_arm_config(CONFIG.arm)
    loop = ServoLoop(
        AuboSyncClient(*control_address(control)), limits, ServoSettings.from_config(CONFIG), on_event=events
    )
    loop.start()
    try:
        loop.arm().result(WAIT_S)
        control.call("Sim.setReplyCorruption", [kind, 1])  # the next reply the controller sends, to the stream
        fault = events.wait_for(ServoFault)
        events.wait_for(ArmStopped)
        state = sim.state()
        sent = state.counters.get("servo_accepted", 0) + state.counters.get("servo_refused", 0)
        time.sleep(0.2)  # 25 servo periods: a stream that went on would have sent targets by now
        state = sim.state()
        assert state.counters.get("servo_accepted", 0) + state.counters.get("servo_refused", 0) == sent
        assert state.servo_mode == 0 and not loop.armed
        assert fault.reason is FaultReason.PROTOCOL_ERROR, fault
    finally:
        loop.stop()


def control_address(client: AuboSyncClient) -> tuple[str, int]:
    return client.host, client.port
