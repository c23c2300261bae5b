"""A deliberately plain JSON-RPC client over an asyncio stream, for testing the simulated controller.

Independent of the harvestd driver: it writes raw bytes and splits replies with the shared stream
decoder, so tests see exactly what travels on the wire.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Awaitable, Callable
from typing import Any

from harvestd.drivers.json_stream import JsonStreamDecoder
from sim_drivers.arcs import SimArcsServer, SimArmParams

QUICK = SimArmParams(poweron_s=0.02, brake_release_s=0.02, poweroff_s=0.02)
WAIT_S = 5.0  # upper bound on any wait; tests poll, they do not time


class RawClient:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer
        self.decoder = JsonStreamDecoder(max_message_bytes=16 << 20)
        self.pending: list[Any] = []
        self.next_id = 0

    @classmethod
    async def connect(cls, port: int) -> RawClient:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        return cls(reader, writer)

    async def send_raw(self, data: bytes) -> None:
        self.writer.write(data)
        await self.writer.drain()

    async def send(self, method: str, *params: Any, request_id: Any = None) -> Any:
        if request_id is None:
            self.next_id += 1
            request_id = self.next_id
        message = {"jsonrpc": "2.0", "id": request_id, "method": method, "params": list(params)}
        await self.send_raw(json.dumps(message, separators=(",", ":")).encode())
        return request_id

    async def recv(self, timeout: float = WAIT_S) -> Any:
        """The next complete message from the server."""
        while not self.pending:
            data = await asyncio.wait_for(self.reader.read(1 << 20), timeout)
            if not data:
                raise ConnectionError("the server closed the connection")
            self.pending += self.decoder.feed(data)
        return self.pending.pop(0)

    async def request(self, method: str, *params: Any) -> dict[str, Any]:
        """Send one request and return the whole reply (which must carry the same id)."""
        request_id = await self.send(method, *params)
        reply = await self.recv()
        assert reply["id"] == request_id, reply
        return reply

    async def call(self, method: str, *params: Any) -> Any:
        reply = await self.request(method, *params)
        assert "error" not in reply, reply
        return reply["result"]

    async def closed_by_server(self, timeout: float = WAIT_S) -> bool:
        """True once the server has closed this connection (after any replies still in flight)."""
        while True:
            try:
                data = await asyncio.wait_for(self.reader.read(1 << 20), timeout)
            except ConnectionResetError:
                return True
            if not data:
                return True
            self.pending += self.decoder.feed(data)

    async def close(self) -> None:
        self.writer.close()
        await self.writer.wait_closed()


async def wait_for(predicate: Callable[[], Awaitable[bool]], timeout: float = WAIT_S) -> None:
    """Poll `predicate` until it holds; fail after `timeout` (a bound, not a timing assertion)."""
    deadline = time.monotonic() + timeout
    while not await predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not reached within {timeout} s")
        await asyncio.sleep(0.005)


async def running(client: RawClient) -> None:
    """Power the arm up and wait until it is Running."""
    assert await client.call("rob1.RobotManage.poweron") == 0

    async def mode_is(mode: str) -> bool:
        return await client.call("rob1.RobotState.getRobotModeType") == mode

    await wait_for(lambda: mode_is("Idle"))
    assert await client.call("rob1.RobotManage.startup") == 0
    await wait_for(lambda: mode_is("Running"))


async def steady(client: RawClient) -> None:
    async def is_steady() -> bool:
        return await client.call("rob1.RobotState.isSteady") is True

    await wait_for(is_steady)


async def start_server(**kwargs: Any) -> SimArcsServer:
    kwargs.setdefault("arm", QUICK)
    server = SimArcsServer(**kwargs)
    await server.start()
    return server
