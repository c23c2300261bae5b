"""Both arm clients against a tiny scripted controller that misbehaves in ways the simulator cannot.

The scripted controller is a real asyncio TCP server in its own thread (so the blocking client can talk to
it too); each test hands it a coroutine that answers every request, or does something worse.
"""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from collections.abc import Awaitable, Callable, Iterator
from typing import Any

import pytest

from harvestd.drivers.aubo_rpc import AuboRpcClient
from harvestd.drivers.aubo_sync import AuboSyncClient
from harvestd.drivers.aubo_types import (
    AuboConnectionError,
    AuboProtocolError,
    AuboTimeoutError,
    MethodNotFoundError,
    ParseError,
    RobotMode,
)
from harvestd.drivers.json_stream import JsonStreamDecoder

Handler = Callable[[dict[str, Any], asyncio.StreamWriter], Awaitable[None]]
JOINTS = [0.1, -0.2, 0.3, -0.4, 0.5, -0.6]


def reply(request: dict[str, Any], result: Any, **overrides: Any) -> bytes:
    return json.dumps({"jsonrpc": "2.0", "id": request["id"], "result": result, **overrides}).encode()


async def answer_joints(request: dict[str, Any], writer: asyncio.StreamWriter) -> None:
    writer.write(reply(request, JOINTS))


class ScriptedController:
    """JSON-RPC server whose every answer is the test's `handler`; records requests and connections."""

    def __init__(self, handler: Handler) -> None:
        self.handler = handler
        self.requests: list[dict[str, Any]] = []
        self.connections = 0
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    def start(self, port: int = 0) -> int:
        self._thread.start()
        self._server = asyncio.run_coroutine_threadsafe(
            asyncio.start_server(self._serve, "127.0.0.1", port, reuse_address=True), self._loop
        ).result(5)
        return self._server.sockets[0].getsockname()[1]

    def stop(self) -> None:
        if self._loop.is_closed():
            return

        async def shutdown() -> None:
            assert self._server is not None
            self._server.close()
            for task in asyncio.all_tasks():
                if task is not asyncio.current_task():
                    task.cancel()

        asyncio.run_coroutine_threadsafe(shutdown(), self._loop).result(5)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)
        self._loop.close()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        decoder = JsonStreamDecoder()
        try:
            while data := await reader.read(65536):
                for request in decoder.feed(data):
                    self.requests.append(request)
                    task = asyncio.create_task(self.handler(request, writer))
                    self._tasks.add(task)
                    task.add_done_callback(self._tasks.discard)
        except ConnectionError:
            pass
        finally:
            writer.close()


@pytest.fixture
def scripted() -> Iterator[Callable[..., tuple[ScriptedController, int]]]:
    servers: list[ScriptedController] = []

    def make(handler: Handler, port: int = 0) -> tuple[ScriptedController, int]:
        server = ScriptedController(handler)
        servers.append(server)
        return server, server.start(port)

    yield make
    for server in servers:
        server.stop()


def fast_client(port: int, **kwargs: Any) -> AuboRpcClient:
    options = {"call_timeout": 0.3, "backoff_min": 0.01, "backoff_max": 0.05, **kwargs}
    return AuboRpcClient("127.0.0.1", port, **options)


# --- asyncio client ---------------------------------------------------------------------------------------------


async def test_many_concurrent_calls_answered_out_of_order_each_get_their_own(scripted):
    async def reverse_order(request, writer):
        # Later requests are answered sooner; each answer is the index carried in its method name.
        index = int(request["method"].rsplit("_", 1)[1])
        await asyncio.sleep(0.002 * (20 - index))
        writer.write(reply(request, index))

    _, port = scripted(reverse_order)
    async with fast_client(port) as client:
        results = await asyncio.gather(*(client.call(f"probe_{i}") for i in range(20)))
    assert results == list(range(20))


async def test_reply_split_into_single_bytes_is_reassembled(scripted):
    async def trickle(request, writer):
        for byte in reply(request, JOINTS):
            writer.write(bytes([byte]))
            await writer.drain()
            await asyncio.sleep(0)

    _, port = scripted(trickle)
    async with fast_client(port) as client:
        assert (await client.joint_positions()).tolist() == JOINTS


async def test_wrong_id_is_a_protocol_error_and_the_client_keeps_working(scripted):
    async def wrong_id_first(request, writer):
        if request["id"] == 1:
            writer.write(reply(request, JOINTS, id=1000))
        else:
            await answer_joints(request, writer)

    server, port = scripted(wrong_id_first)
    async with fast_client(port) as client:
        with pytest.raises(AuboProtocolError, match=r"getJointPositions.*1000"):
            await client.joint_positions()
        assert (await client.joint_positions()).tolist() == JOINTS
        assert client.health.malformed == 1
    assert server.connections == 1


async def test_reply_after_the_timeout_is_dropped_and_counted_late(scripted):
    async def first_is_late(request, writer):
        if request["id"] == 1:
            await asyncio.sleep(0.6)
        await answer_joints(request, writer)

    server, port = scripted(first_is_late)
    async with fast_client(port, call_timeout=0.2) as client:
        with pytest.raises(AuboTimeoutError, match="no reply within 200 ms"):
            await client.joint_positions()
        assert (await client.joint_positions()).tolist() == JOINTS  # answered while the late one is pending
        for _ in range(100):
            if client.health.late_replies:
                break
            await asyncio.sleep(0.01)
        health = client.health
        assert (health.timeouts, health.late_replies, health.malformed) == (1, 1, 0)
        assert (await client.joint_positions()).tolist() == JOINTS
    assert server.connections == 1


async def test_huge_reply_drops_the_connection_then_reconnects(scripted):
    async def huge_first(request, writer):
        if request["id"] == 1:
            writer.write(reply(request, ["x" * 1000] * 300))
        else:
            await answer_joints(request, writer)

    server, port = scripted(huge_first)
    async with fast_client(port, max_message_bytes=64 * 1024) as client:
        with pytest.raises(AuboProtocolError, match="exceeds 65536 bytes"):
            await client.joint_positions()
        await client.wait_connected(2.0)
        assert (await client.joint_positions()).tolist() == JOINTS
        assert client.health.reconnects == 1
    assert server.connections == 2


async def test_half_a_message_then_close_fails_the_call_and_reconnects(scripted):
    async def half_then_close(request, writer):
        if request["id"] == 1:
            writer.write(reply(request, JOINTS)[:20])
            await writer.drain()
            writer.close()
        else:
            await answer_joints(request, writer)

    server, port = scripted(half_then_close)
    async with fast_client(port) as client:
        with pytest.raises(AuboConnectionError, match="closed the connection"):
            await client.joint_positions()
        await client.wait_connected(2.0)
        assert (await client.joint_positions()).tolist() == JOINTS
    assert server.connections == 2


async def test_lost_connection_fails_calls_in_flight_and_never_resends_them(scripted):
    async def close_on_move(request, writer):
        if request["method"].endswith("moveJoint"):
            writer.close()
        else:
            writer.write(reply(request, "Running"))

    server, port = scripted(close_on_move)
    async with fast_client(port) as client:
        with pytest.raises(AuboConnectionError):
            await client.move_joint(JOINTS, 1.0, 1.0)
        with pytest.raises(AuboConnectionError, match="not connected"):
            await client.robot_mode()  # fails fast while reconnecting; nothing is queued
        await client.wait_connected(2.0)
        assert await client.robot_mode() is RobotMode.RUNNING
    moves = [r for r in server.requests if r["method"].endswith("moveJoint")]
    assert len(moves) == 1


@pytest.mark.parametrize(
    ("raw", "match"),
    [
        (b"hello, this is not JSON\n", "unparseable reply"),
        (b"[1, 2, 3]", "not a JSON object"),
        (b'{"jsonrpc": "1.0", "id": 1, "result": 0}', "without jsonrpc 2.0"),
        (b'{"jsonrpc": "2.0", "id": "1", "result": 0}', "invalid id"),
        (b'{"jsonrpc": "2.0", "id": 1}', "without a result"),
        (b'{"jsonrpc": "2.0", "id": 1, "result": [NaN, 0, 0, 0, 0, 0]}', "unparseable reply"),
    ],
)
async def test_garbage_reply_is_a_protocol_error_not_a_crash(scripted, raw, match):
    async def garbage_first(request, writer):
        writer.write(raw if request["id"] == 1 else reply(request, JOINTS))

    server, port = scripted(garbage_first)
    async with fast_client(port) as client:
        with pytest.raises(AuboProtocolError, match=match):
            await client.joint_positions()
        assert (await client.joint_positions()).tolist() == JOINTS
        assert client.health.malformed == 1
    assert server.connections == 1


@pytest.mark.parametrize(
    ("result", "call"),
    [
        ([0.0] * 5, "joint_positions"),
        (["0"] * 6, "joint_positions"),
        ([1e999] * 6, "tcp_pose"),
        ([True] * 6, "joint_speeds"),
        ("Flying", "robot_mode"),
        (3, "safety_mode"),
        (1, "is_steady"),
        ({"a": [0] * 6, "alpha": [0] * 6, "d": [0] * 6, "theta": [0] * 6}, "kinematics_param"),
        ([], "robot_names"),
        (0.0, "power_on"),
    ],
)
async def test_result_of_the_wrong_type_is_a_protocol_error(scripted, result, call):
    async def wrong_type(request, writer):
        writer.write(reply(request, result))

    _, port = scripted(wrong_type)
    async with fast_client(port) as client:
        args = (True,) if call == "kinematics_param" else ()
        with pytest.raises(AuboProtocolError):
            await getattr(client, call)(*args)
        assert client.health.malformed == 1


async def test_error_reply_with_a_null_id_fails_the_waiting_call(scripted):
    async def parse_error(request, writer):
        writer.write(b'{"jsonrpc":"2.0","id":null,"error":{"code":-32700,"message":"Parse error"}}')

    _, port = scripted(parse_error)
    async with fast_client(port) as client:
        with pytest.raises(ParseError, match="getJointPositions: JSON-RPC error -32700"):
            await client.joint_positions()


async def test_error_object_maps_to_its_rpc_error(scripted):
    async def unknown(request, writer):
        error = {"code": -32601, "message": "Method not found"}
        writer.write(json.dumps({"jsonrpc": "2.0", "id": request["id"], "error": error}).encode())

    _, port = scripted(unknown)
    async with fast_client(port) as client:
        with pytest.raises(MethodNotFoundError) as caught:
            await client.call("rob1.Nothing.here")
    assert (caught.value.code, caught.value.method) == (-32601, "rob1.Nothing.here")


async def test_silent_controller_times_out_every_call_without_hanging(scripted):
    async def never(request, writer):
        return

    _, port = scripted(never)
    async with fast_client(port, call_timeout=0.05) as client:
        results = await asyncio.gather(*(client.robot_mode() for _ in range(5)), return_exceptions=True)
        assert all(isinstance(r, AuboTimeoutError) for r in results)
        assert client.health.timeouts == 5
        assert client.is_connected


async def test_start_up_retries_are_bounded_and_name_the_address():
    port = _closed_port()
    client = fast_client(port, connect_timeout=0.2)
    with pytest.raises(AuboConnectionError, match=rf"after 3 attempts: 127\.0\.0\.1:{port}: Connection refused"):
        await client.connect_with_retries(2)
    assert not client.is_connected
    with pytest.raises(AuboConnectionError, match="closed"):
        await client.robot_mode()


async def test_reconnects_when_the_controller_comes_back(scripted):
    server, port = scripted(answer_joints)
    client = fast_client(port)
    await client.connect()
    server.stop()
    for _ in range(200):
        if not client.is_connected:
            break
        await asyncio.sleep(0.01)
    assert not client.health.connected
    with pytest.raises(AuboConnectionError, match="reconnecting"):
        await client.joint_positions()
    scripted(answer_joints, port)  # the controller is back at the same address
    try:
        await client.wait_connected(3.0)
        assert (await client.joint_positions()).tolist() == JOINTS
        assert client.health.reconnects >= 1
    finally:
        await client.close()


def test_argument_checks_refuse_to_send_non_finite_or_misshapen_targets():
    client = AuboRpcClient("127.0.0.1", 1)
    with pytest.raises(ValueError, match="non-finite"):
        asyncio.run(client.servo_joint([0, 0, float("nan"), 0, 0, 0]))
    with pytest.raises(ValueError, match="expected 6 joint values"):
        asyncio.run(client.move_joint([0, 0, 0], 1.0, 1.0))


# --- blocking client ------------------------------------------------------------------------------------------


def test_sync_client_drops_a_late_reply_and_stays_in_step(scripted):
    async def first_is_late(request, writer):
        if request["id"] == 1:
            await asyncio.sleep(0.2)
            writer.write(reply(request, [9.0] * 6))
        else:
            await answer_joints(request, writer)

    _, port = scripted(first_is_late)
    with AuboSyncClient("127.0.0.1", port, timeout=0.05) as client:
        with pytest.raises(AuboTimeoutError):
            client.joint_positions()
        time.sleep(0.25)  # the late reply is now in the socket, ahead of the next answer
        assert client.joint_positions().tolist() == JOINTS
        health = client.health
        assert (health.timeouts, health.late_replies, health.malformed) == (1, 1, 0)


@pytest.mark.parametrize(
    ("raw", "error", "connected_after"),
    [
        (b'{"jsonrpc":"2.0","id":77,"result":0}', AuboProtocolError, True),
        (b"garbage\n", AuboProtocolError, True),
        (b'{"jsonrpc":"2.0","id":1,"result":"' + b"x" * 200_000 + b'"}', AuboProtocolError, False),
        (b'{"jsonrpc":"2.0","id":1,"res', AuboConnectionError, False),
    ],
)
def test_sync_client_hostile_replies(scripted, raw, error, connected_after):
    async def hostile_first(request, writer):
        if request["id"] == 1:
            writer.write(raw)
            if raw.endswith(b'"res'):
                await writer.drain()
                writer.close()
        else:
            writer.write(reply(request, 0))

    _, port = scripted(hostile_first)
    client = AuboSyncClient("127.0.0.1", port, timeout=0.5, max_message_bytes=16 * 1024)
    client.connect()
    try:
        with pytest.raises(error):
            client.servo_joint(JOINTS)
        assert client.is_connected is connected_after
        if not connected_after:
            client.connect()
        assert client.servo_joint(JOINTS) == 0
    finally:
        client.close()


def test_sync_client_unreachable_names_the_address():
    port = _closed_port()
    with pytest.raises(AuboConnectionError, match=rf"127\.0\.0\.1:{port}: Connection refused"):
        AuboSyncClient("127.0.0.1", port).connect()


# --- helpers ----------------------------------------------------------------------------------------------------


def _closed_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]
