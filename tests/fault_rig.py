"""A daemon in this process between the simulated controller and the simulated world, watched from outside.

What the fault tests look at is what an operator or an auditor could: the simulated controller's own logs
(every servo target it accepted with its arrival time, every stopJoint, its modes and counters), a second
zenoh session subscribed to the daemon's `state` and `pick`, and the MCAP recording read back after the
daemon has shut down. The worker runs in a thread of this process (`worker_placement="thread"`) only where a
test must reach the simulated camera to inject its faults.

Every wait is an upper bound, never a timing assertion; detection times are asserted against bounds derived
from the configuration.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import json
import logging
import queue
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from mcap.reader import make_reader
from sim_controller import WorldController

from harvestd.commands.run import WorldScene
from harvestd.config import Config, ServoConfig, ZenohConfig
from harvestd.daemon import Daemon
from harvestd.drivers.aubo_types import AuboConnectionError, AuboTimeoutError
from harvestd.states import State
from harvestd.telemetry import open_session
from harvestd.worker import WorkerPlacement

WAIT_S = 60.0
START_WAIT_S = 180.0  # start-up (the worker loads torch and renders the first scene) on a machine others load too
SEED = 8  # a greenhouse whose best-scored ripe trusses the planner accepts
# This VM's host stalls its cores now and then for tens of milliseconds: the stream tolerates longer silences
# than the defaults before it calls the controller lost (as in test_daemon), and the bounds below follow.
FAULT_SERVO = ServoConfig(reply_timeout_s=0.25, max_missed_replies=4)
VM_SLACK_S = 1.0  # added to every detection bound: the loaded 2-core VM, never the daemon's budget
MOVING = (State.APPROACHING, State.CUTTING, State.RETRACTING, State.PLACING)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def silence_bound_s(config: Config) -> float:
    """The longest a silent controller may go unnoticed: every tolerated late reply, and the one past them."""
    servo = config.servo
    return (servo.max_missed_replies + 1) * (servo.reply_timeout_s + 1.0 / servo.rate_hz) + VM_SLACK_S


def connection_bound_s(config: Config) -> float:
    """A closed connection fails the tick's own send or receive."""
    servo = config.servo
    return 1.0 / servo.rate_hz + servo.reply_timeout_s + VM_SLACK_S


def mode_poll_bound_s(config: Config) -> float:
    """A stop raised by the controller is seen by the next mode poll (or the next target refused)."""
    servo = config.servo
    return 1.0 / servo.state_poll_hz + 2.0 / servo.rate_hz + servo.reply_timeout_s + VM_SLACK_S


class Listener:
    """A zenoh session of its own, subscribed to the daemon's `state` and `pick` (what an operator sees)."""

    def __init__(self, endpoint: str, robot_id: str) -> None:
        self.session = open_session(ZenohConfig(connect=(endpoint,)), listen=())
        self._messages: queue.SimpleQueue[tuple[float, str, dict[str, Any]]] = queue.SimpleQueue()
        self.seen: list[tuple[float, str, dict[str, Any]]] = []
        for name in ("state", "pick"):
            self.session.declare_subscriber(f"harvestd/{robot_id}/{name}", self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[1]
        self._messages.put((time.monotonic(), name, json.loads(sample.payload.to_bytes())))

    def messages(self, name: str) -> list[tuple[float, dict[str, Any]]]:
        while not self._messages.empty():
            self.seen.append(self._messages.get())
        return [(t, m) for t, n, m in self.seen if n == name]

    def faults(self) -> list[tuple[float, str]]:
        """(arrival, reason) of every `state` message in fault."""
        return [(t, m["fault"]) for t, m in self.messages("state") if m["mode"] == "fault"]

    def close(self) -> None:
        self.session.close()


class Relay:
    """A TCP relay between the daemon and the simulated controller that can make the controller unreachable.

    During an outage (`cut(seconds)`) every relayed connection is dropped and every new one is accepted and
    closed at once, as a rebooting controller's network would; the times of those attempts are kept, so a
    test can tell reconnecting with backoff from hammering. Its own thread and event loop.
    """

    def __init__(self, host: str, port: int) -> None:
        self._target = (host, port)
        self._loop = asyncio.new_event_loop()
        self._down_until = 0.0
        self._links: set[asyncio.StreamWriter] = set()
        self.refused: list[float] = []  # connections closed during an outage, when
        started: concurrent.futures.Future[int] = concurrent.futures.Future()
        self._thread = threading.Thread(target=self._run, args=(started,), name="relay", daemon=True)
        self._thread.start()
        self.port = started.result(timeout=10.0)

    def cut(self, seconds: float) -> None:
        """Unreachable from now for `seconds`: the links open now drop at once."""
        self._loop.call_soon_threadsafe(self._cut, seconds)

    def _cut(self, seconds: float) -> None:
        self._down_until = time.monotonic() + seconds
        for writer in list(self._links):
            writer.transport.abort()

    def close(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10.0)

    def _run(self, started: concurrent.futures.Future[int]) -> None:
        server = self._loop.run_until_complete(asyncio.start_server(self._serve, "127.0.0.1", 0))
        started.set_result(server.sockets[0].getsockname()[1])
        self._loop.run_forever()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if time.monotonic() < self._down_until:
            self.refused.append(time.monotonic())
            writer.transport.abort()
            return
        upstream_reader, upstream = await asyncio.open_connection(*self._target)
        self._links.update((writer, upstream))
        await asyncio.gather(_pipe(reader, upstream), _pipe(upstream_reader, writer))
        self._links.difference_update((writer, upstream))


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    try:
        while data := await reader.read(65536):
            writer.write(data)
            await writer.drain()
    except ConnectionError:
        pass
    finally:
        writer.transport.abort()


class DaemonLog(logging.Handler):
    """The daemon's log lines (its notes: what the recording's /events gets), readable while it runs."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


class FaultRig(WorldController):
    """The simulated controller with the world on its tool outputs, a control connection (the test's own,
    never through the relay), and a daemon's config."""

    def __init__(
        self, tmp: Path, *, max_retries: int = 5, relay: bool = False, seed: int = SEED, **overrides: Any
    ) -> None:
        super().__init__(seed)
        base, host, port = self.base, self.host, self.port
        self.relay = Relay(host, port) if relay else None
        if self.relay is not None:
            port = self.relay.port
        self.recording = tmp / "faults.mcap"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.config = dataclasses.replace(
            base,
            arm=dataclasses.replace(base.arm, host=host, port=port, reconnect_backoff_max_s=0.5),
            zenoh=ZenohConfig(listen=(self.endpoint,)),
            servo=FAULT_SERVO,
            harvest=dataclasses.replace(base.harvest, max_retries=max_retries),
            record=dataclasses.replace(base.record, path=str(self.recording)),
            **overrides,
        )
        self.lines: list[str] = []
        self.listener: Listener | None = None
        self.log = DaemonLog()
        logger = logging.getLogger("harvestd.daemon")
        self._log_level = logger.level
        logger.addHandler(self.log)
        logger.setLevel(logging.INFO)

    def daemon(self, worker_placement: WorkerPlacement = "process") -> Daemon:
        return Daemon(
            self.config, scene_source=WorldScene(self.world), say=self.lines.append, worker_placement=worker_placement
        )

    def listen(self) -> Listener:
        self.listener = Listener(self.endpoint, self.config.robot_id)
        return self.listener

    # --- the simulated controller's side -------------------------------------------------------------------

    def call(self, method: str, *params: Any) -> Any:
        """A Sim.* call on the test's own connection, reconnecting once if a fault closed it."""
        for attempt in (1, 2):
            try:
                return self.control.call(method, params)
            except (AuboConnectionError, AuboTimeoutError):
                if attempt == 2:
                    raise
                self.control.close()
                self.control.connect()
        raise AssertionError("unreachable")

    def call_quickly(self, method: str, *params: Any) -> Any:
        """A Sim.* call whose reply may never come (dropped replies): AuboTimeoutError after half a second."""
        return self.control.call(method, params, timeout=0.5)

    def accepted(self, start: int = 0) -> np.ndarray:
        """Rows `[t_arrival, q1..q6]` of the servo targets the controller accepted, from index `start`."""
        return self.sim.servo_log(start)[1]

    def accepted_count(self) -> int:
        return self.sim.servo_log(0)[0]

    def stop_joint_times(self) -> list[float]:
        return list(self.call("Sim.getState")["stop_joint_times"])

    def counters(self) -> dict[str, int]:
        return dict(self.sim.state().counters)

    def close(self) -> None:
        if self.listener is not None:
            self.listener.close()
        logger = logging.getLogger("harvestd.daemon")
        logger.removeHandler(self.log)
        logger.setLevel(self._log_level)
        if self.relay is not None:
            self.relay.close()
        super().close()

    # --- the recording, read back --------------------------------------------------------------------------

    def recorded(self) -> dict[str, list[dict[str, Any]]]:
        """Every message of the (closed) recording by topic."""
        with self.recording.open("rb") as stream:
            reader = make_reader(stream)
            assert reader.get_summary() is not None, "the recording was not closed cleanly"
            messages: dict[str, list[dict[str, Any]]] = {}
            for _, channel, message in reader.iter_messages():
                messages.setdefault(channel.topic, []).append(json.loads(message.data))
        return messages

    def recorded_events(self) -> list[str]:
        return [m["message"] for m in self.recorded().get("/events", [])]


async def wait_for(condition: Callable[[], bool], what: str, timeout: float = WAIT_S) -> float:
    """Poll until `condition`; returns when it was seen true (time.monotonic())."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.005)
    return time.monotonic()


async def started(daemon: Daemon) -> asyncio.Task[int]:
    task = asyncio.create_task(daemon.run())
    ready = asyncio.create_task(daemon.wait_started())
    await asyncio.wait({task, ready}, timeout=START_WAIT_S, return_when=asyncio.FIRST_COMPLETED)
    if task.done():
        task.result()
    assert ready.done(), "the daemon did not start"
    return task


async def command_until_accepted(daemon: Daemon, verb: str) -> float:
    """Send `verb` until accepted (refused while the driver reconnects); returns when it was accepted."""
    deadline = time.monotonic() + WAIT_S
    while not (reply := await daemon.command(verb, {})).accepted:
        assert "not connected yet" in reply.reason, reply.reason
        assert time.monotonic() < deadline, f"{verb} still refused: {reply.reason}"
        await asyncio.sleep(0.05)
    return time.monotonic()


async def shut_down(daemon: Daemon, run: asyncio.Task[int]) -> None:
    daemon.request_shutdown()
    assert await asyncio.wait_for(run, WAIT_S) == 0
