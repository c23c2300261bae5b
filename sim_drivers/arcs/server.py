"""The simulated ARCS controller as a real asyncio TCP server: connections, framing, replies, the cycle.

Each client has its own connection and stream decoder; all share one `SimRobot`. Requests take
effect in arrival order as they are decoded; each connection's replies leave through its own queue
in request order (after the injected reply delay, if any). A message over the size bound closes
its connection (the stream cannot be resynchronised); unparseable messages are answered with
-32700 and the connection goes on. A client that stops reading its replies is dropped once
`max_pending_replies` wait for the socket. The motion cycle is a separate task on fixed deadlines that catches
up after a late wake-up, so simulated time keeps pace with the wall clock whatever clients do;
`Sim.stall` freezes reading and answering but not the cycle.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from harvestd.drivers.json_stream import JsonParseError, JsonStreamDecoder, JsonStreamOverflow
from sim_drivers.arcs.faults import ReplyFaults
from sim_drivers.arcs.methods import build_methods
from sim_drivers.arcs.protocol import Dispatcher, Method
from sim_drivers.arcs.robot import RobotSnapshot, SimArmParams, SimRobot, ToolOutputCallback

log = logging.getLogger(__name__)

READ_CHUNK = 65536
MAX_CATCH_UP_CYCLES = 200  # after a longer freeze of the event loop, simulated time skips ahead


class _Connection:
    """One client: its reply queue, drained in order by a writer task."""

    def __init__(self, writer: asyncio.StreamWriter, max_pending: int) -> None:
        self._writer = writer
        self._max_pending = max_pending
        self._queue: asyncio.Queue[tuple[float, bytes] | None] = asyncio.Queue()
        self.closing = False
        self._task = asyncio.create_task(self._drain())
        peer = writer.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)

    def send(self, data: bytes, not_before: float) -> bool:
        """Queue a reply; False when too many replies wait for the socket (the client stopped reading)."""
        if self._queue.qsize() >= self._max_pending:
            return False
        self._queue.put_nowait((not_before, data))
        return True

    def close_after_replies(self) -> None:
        """Close once every reply queued so far has been sent; answer nothing more."""
        if not self.closing:
            self.closing = True
            self._queue.put_nowait(None)

    async def _drain(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            while (item := await self._queue.get()) is not None:
                not_before, data = item
                if (wait := not_before - loop.time()) > 0:
                    await asyncio.sleep(wait)
                self._writer.write(data)
                await self._writer.drain()
        except ConnectionError:
            pass
        finally:
            self.closing = True
            self._writer.close()

    def abort(self) -> None:
        self.closing = True
        self._writer.transport.abort()

    async def close(self) -> None:
        self.closing = True
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task


class SimArcsServer:
    """The simulated AUBO ARCS controller on `host:port` (port 0: any free port)."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        model: str = "aubo_i3",
        cycle_s: float = 0.005,
        *,
        arm: SimArmParams | None = None,
        on_tool_output: ToolOutputCallback | None = None,
        extra_methods: Mapping[str, Method] | None = None,
        max_message_bytes: int = 1 << 20,
        max_pending_replies: int = 4096,
    ) -> None:
        self.host = host
        self._requested_port = port
        self.robot = SimRobot(model, cycle_s, arm or SimArmParams(), time.monotonic, on_tool_output)
        self.faults = ReplyFaults()
        self._dispatcher = Dispatcher({**build_methods(self.robot, self), **(extra_methods or {})})
        self._max_message_bytes = max_message_bytes
        self._max_pending = max_pending_replies
        self._connections: set[_Connection] = set()
        self._handlers: set[asyncio.Task[None]] = set()
        self._after_reply: list[Callable[[], None]] = []
        self._stalled_until = 0.0
        self._counters: Counter[str] = Counter()
        self._server: asyncio.Server | None = None
        self._cycle_task: asyncio.Task[None] | None = None
        self.port = 0

    async def start(self) -> int:
        """Listen and start the motion cycle; returns the bound port."""
        self._server = await asyncio.start_server(self._serve, self.host, self._requested_port)
        self.port = self._server.sockets[0].getsockname()[1]
        self._cycle_task = asyncio.create_task(self._cycle())
        self._cycle_task.add_done_callback(_report_cycle_end)
        return self.port

    async def stop(self) -> None:
        """Stop listening, drop every client, stop the cycle."""
        if self._server is not None:
            self._server.close()
        for connection in list(self._connections):
            connection.abort()  # its handler sees the end of the stream and cleans up
        await asyncio.gather(*self._handlers, return_exceptions=True)
        if self._cycle_task is not None:
            self._cycle_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._cycle_task
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None

    def state(self) -> RobotSnapshot:
        return self.robot.snapshot(self.counters())

    def servo_log(self, start: int = 0) -> tuple[int, NDArray[np.float64]]:
        """Rows `[t_arrival, q1..q6]` of every accepted servo target from index `start`, and the next index."""
        return self.robot.servo_log.read(start, self.robot.servo_log.count)

    # ---- hooks for the Sim.* methods ----

    def after_reply(self, action: Callable[[], None]) -> None:
        self._after_reply.append(action)

    def close_connections(self) -> None:
        for connection in list(self._connections):
            connection.close_after_replies()

    def stall(self, seconds: float) -> None:
        self._stalled_until = time.monotonic() + seconds

    def counters(self) -> dict[str, int]:
        return {**self._counters, "connections_open": len(self._connections)}

    # ---- internals ----

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._handlers.add(task)
        connection = _Connection(writer, self._max_pending)
        self._connections.add(connection)
        self._counters["connections"] += 1
        decoder = JsonStreamDecoder(self._max_message_bytes)
        try:
            while not connection.closing:
                await self._wait_while_stalled()
                data = await reader.read(READ_CHUNK)
                if not data:
                    break
                try:
                    messages = decoder.feed(data)
                except JsonStreamOverflow as exc:
                    log.warning("sim ARCS: closing %s: %s", connection.peer, exc)
                    self._counters["oversized_messages"] += 1
                    break
                for message in messages:
                    await self._wait_while_stalled()
                    if connection.closing:
                        break
                    self._answer(connection, message)
                await asyncio.sleep(0)  # a flooding client must not starve the cycle or the others
        except ConnectionError:
            pass
        finally:
            self._connections.discard(connection)
            await connection.close()
            self._handlers.discard(task)

    def _answer(self, connection: _Connection, message: Any) -> None:
        self._counters["requests"] += 1
        if isinstance(message, JsonParseError):
            self._counters["parse_errors"] += 1
        reply = self._dispatcher.handle(message)
        if reply is not None:
            if self.faults.should_drop():
                self._counters["replies_dropped"] += 1
            elif connection.send(self.faults.encode(reply), time.monotonic() + self.faults.delay_s):
                self._counters["replies"] += 1
            else:
                log.warning("sim ARCS: dropping %s: it does not read its replies", connection.peer)
                self._counters["clients_not_reading"] += 1
                connection.abort()
        actions, self._after_reply = self._after_reply, []
        for action in actions:
            action()

    async def _wait_while_stalled(self) -> None:
        while (left := self._stalled_until - time.monotonic()) > 0:
            await asyncio.sleep(left)

    async def _cycle(self) -> None:
        dt = self.robot.dt
        deadline = time.monotonic()
        while True:
            deadline += dt
            await asyncio.sleep(max(0.0, deadline - time.monotonic()))
            behind = int((time.monotonic() - deadline) / dt)
            if behind > MAX_CATCH_UP_CYCLES:
                self._counters["cycle_skips"] += 1
                deadline += behind * dt
                behind = 0
            for _ in range(1 + behind):
                self.robot.step()
            deadline += behind * dt


def _report_cycle_end(task: asyncio.Task[None]) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.error("sim ARCS: the motion cycle died", exc_info=task.exception())
