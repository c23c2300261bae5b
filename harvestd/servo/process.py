"""The servo loop in a spawned process of its own, so that no thread of the daemon can hold its GIL.

`ServoProcess` has `ServoLoop`'s interface, forwarded over a pipe; the child brakes the arm to rest and
leaves servo mode when the pipe ends or the daemon dies. `docs/servo.md` describes the child's threads.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import itertools
import logging
import multiprocessing
import os
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any

import numpy as np
from numpy.typing import NDArray

from harvestd.config import ArmConfig
from harvestd.control.limiter import JointLimits
from harvestd.drivers.aubo_sync import AuboSyncClient
from harvestd.servo.loop import ServoLoop
from harvestd.servo.messages import FaultReason, ServoEvent, ServoFault, ServoStateError
from harvestd.servo.realtime import RealtimeStatus, lock_memory, name_current_thread, set_process_threads
from harvestd.servo.samples import SampleFanout, SampleRing
from harvestd.servo.settings import ServoSettings
from harvestd.servo.statistics import LoopStats, RollingTiming
from harvestd.servo.trajectory import StreamTrajectory

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

SEND_INTERVAL_S = 0.02  # samples reach the daemon at most this late (telemetry publishes at 125 Hz in batches)
STATS_INTERVAL_S = 0.25
START_TIMEOUT_S = 30.0  # spawning imports numpy, scipy and ruckig: seconds on a loaded machine
_PR_SET_PDEATHSIG = 1


@dataclass(frozen=True)
class _Status:
    """The child loop's state as of a message: what `armed`, `fault` and `alive` answer on the daemon's side."""

    armed: bool
    fault: ServoFault | None
    alive: bool


class ServoProcess(SampleFanout):
    """The daemon's handle on the servo loop's process: `ServoLoop`'s interface, forwarded over a pipe."""

    def __init__(
        self,
        arm: ArmConfig,
        limits: JointLimits,
        settings: ServoSettings | None = None,
        on_event: Callable[[ServoEvent], None] | None = None,
    ) -> None:
        super().__init__()
        self.settings = settings or ServoSettings()
        self._arm_config = arm
        self._limits = limits
        self._on_event = on_event or (lambda event: None)
        self._conn: Connection | None = None
        self._process: BaseProcess | None = None
        self._receiver: threading.Thread | None = None
        self._send_lock = threading.Lock()
        self._pending: dict[int, concurrent.futures.Future[Any]] = {}
        self._pending_lock = threading.Lock()
        self._ids = itertools.count(1)
        self._status = _Status(False, None, False)
        self._last_message = 0.0
        self._statistics: LoopStats | None = None
        self._realtime = RealtimeStatus("SCHED_OTHER", 0, "not started")
        self._ended: str | None = None  # why the child is gone, once it is
        self._stopping = False  # stop() was called: the child's end is no fault

    # --- lifecycle -----------------------------------------------------------------------------------------

    def start(self, timeout: float = START_TIMEOUT_S) -> RealtimeStatus:
        """Spawn the child and connect it; returns how its servo thread is scheduled. Connection errors raise here."""
        if self._process is not None:
            raise ServoStateError("the servo process is already started")
        context = multiprocessing.get_context("spawn")
        ours, theirs = context.Pipe(duplex=True)
        process = context.Process(
            target=_serve,
            args=(theirs, self._arm_config, self._limits, self.settings, os.getpid()),
            name="harvestd-servo",
            daemon=True,
        )
        process.start()
        theirs.close()
        self._conn, self._process = ours, process
        if not ours.poll(timeout):
            self._kill()
            raise ServoStateError(f"the servo process did not start within {timeout:.0f} s")
        try:
            kind, payload = ours.recv()
        except (EOFError, OSError):
            self._kill()
            raise ServoStateError(f"the servo process ended at start (exit code {process.exitcode})") from None
        if kind == "failed":
            process.join(5.0)
            raise payload
        self._realtime = payload
        self._last_message = time.monotonic()
        self._receiver = threading.Thread(target=self._receive, name="servo-receiver", daemon=True)
        self._receiver.start()
        return self._realtime

    def stop(self, timeout: float = 5.0) -> None:
        """Brake, leave servo mode and end the child (killed if it does not end within `timeout`)."""
        process = self._process
        if process is None:
            return
        self._stopping = True
        with contextlib.suppress(OSError, ValueError):
            self._post(("shutdown",))
        process.join(timeout)
        if process.is_alive():
            self._kill()
        if self._receiver is not None:
            self._receiver.join(timeout)
        if self._conn is not None:
            self._conn.close()

    def __enter__(self) -> ServoProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- commands ------------------------------------------------------------------------------------------

    def arm(self) -> concurrent.futures.Future[FloatArray]:
        return self._command("arm")

    def execute(self, trajectory: StreamTrajectory) -> concurrent.futures.Future[Any]:
        if abs(trajectory.dt - self.settings.period_s) > 1e-9:
            raise ValueError(f"trajectory dt {trajectory.dt} s is not the servo period {self.settings.period_s} s")
        return self._command("execute", trajectory)

    def hold(self) -> concurrent.futures.Future[FloatArray]:
        return self._command("hold")

    def disarm(self) -> concurrent.futures.Future[None]:
        return self._command("disarm")

    def abort(self, detail: str) -> concurrent.futures.Future[None]:
        return self._command("abort", detail)

    def _command(self, verb: str, *args: Any) -> concurrent.futures.Future[Any]:
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        command_id = next(self._ids)
        with self._pending_lock:
            if self._ended is not None or self._conn is None:
                future.set_exception(ServoStateError(self._ended or "the servo process is not running"))
                return future
            self._pending[command_id] = future
        try:
            self._post((verb, command_id, *args))
        except (OSError, ValueError):
            with self._pending_lock:
                self._pending.pop(command_id, None)
            with contextlib.suppress(concurrent.futures.InvalidStateError):
                future.set_exception(ServoStateError("the servo process is not running"))
        return future

    def _post(self, message: tuple[Any, ...]) -> None:
        assert self._conn is not None
        with self._send_lock:
            self._conn.send(message)

    # --- observation ---------------------------------------------------------------------------------------

    def statistics(self) -> LoopStats:
        stats = self._statistics
        return stats if stats is not None else RollingTiming(2).snapshot(self._realtime.describe())

    @property
    def realtime(self) -> RealtimeStatus:
        return self._realtime

    @property
    def armed(self) -> bool:
        return self._ended is None and self._status.armed

    @property
    def fault(self) -> ServoFault | None:
        return self._status.fault

    @property
    def alive(self) -> bool:
        """The child runs, its servo thread ticked recently, and it said so recently."""
        process = self._process
        return (
            self._ended is None
            and process is not None
            and process.is_alive()
            and self._status.alive
            and time.monotonic() - self._last_message < self.settings.heartbeat_timeout_s
        )

    # --- the receiving thread ------------------------------------------------------------------------------

    def _receive(self) -> None:
        name_current_thread("servo-receiver")
        assert self._conn is not None
        while True:
            try:
                message = self._conn.recv()
            except (EOFError, OSError):
                break
            self._last_message = time.monotonic()
            self._take(message)
        self._child_gone()

    def _take(self, message: tuple[Any, ...]) -> None:
        try:
            self._deliver(message)
        except Exception as exc:  # a consumer's bug: the stream is not watched as it should be, so the arm stops
            log.exception("servo process: a sample sink or the event callback failed")
            self.abort(f"{type(exc).__name__}: {exc}")

    def _deliver(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "samples":
            _, samples, status = message
            self._status = status
            for sample in samples:
                self._offer(sample)
        elif kind == "stats":
            self._statistics = message[1]
        elif kind == "event":
            _, event, status = message
            self._status = status
            self._on_event(event)
        elif kind == "reply":
            _, command_id, ok, value, status = message
            self._status = status
            with self._pending_lock:
                future = self._pending.pop(command_id, None)
            if future is not None:
                (future.set_result if ok else future.set_exception)(value)

    def _child_gone(self) -> None:
        """The pipe ended: after `stop()`, or because the child died. Either way nothing is pending any more."""
        process = self._process
        if process is not None:
            process.join(1.0)
        exit_code = None if process is None else process.exitcode
        with self._pending_lock:
            self._ended = f"the servo process is not running (it ended with exit code {exit_code})"
            pending, self._pending = self._pending, {}
        fault = ServoFault(FaultReason.INTERNAL_ERROR, self._ended, time.monotonic())
        for future in pending.values():
            with contextlib.suppress(concurrent.futures.InvalidStateError):
                future.set_exception(fault)
        if self._status.armed and not self._stopping:  # it died streaming: a fault for the daemon
            self._status = _Status(False, fault, False)
            self._on_event(fault)

    def _kill(self) -> None:
        if self._process is not None and self._process.is_alive():
            self._process.kill()
            self._process.join(5.0)


# --- the child -----------------------------------------------------------------------------------------------


class _ParentGone(Exception):
    """SIGTERM: the daemon died (PR_SET_PDEATHSIG) or someone asked this process to end."""


def _serve(conn: Connection, arm: ArmConfig, limits: JointLimits, settings: ServoSettings, parent: int) -> None:
    """The child's main: start the loop, forward commands until the pipe ends, then brake and leave servo mode."""
    name_current_thread("servo-commands")  # `harvestd-servo` is the servo thread itself
    reading = _CommandReading()
    _follow_parent(parent, reading)
    unlocked = lock_memory()  # no page fault in a tick: the unit grants LimitMEMLOCK=infinity
    if unlocked:
        log.warning("servo process: %s", unlocked)
    outbox: queue.SimpleQueue[tuple[Any, ...] | None] = queue.SimpleQueue()
    samples = SampleRing(256)
    loop: ServoLoop | None = None

    def status() -> _Status:
        assert loop is not None
        return _Status(loop.armed, loop.fault, loop.alive)

    loop = ServoLoop(
        AuboSyncClient.from_config(arm, timeout=settings.reply_timeout_s),
        limits,
        settings,
        on_event=lambda event: outbox.put(("event", event)),
    )
    loop.add_sink(samples)
    try:
        realtime = loop.start()
    except Exception as exc:  # the daemon raises it (an AuboError: no controller there)
        conn.send(("failed", exc))
        return
    set_process_threads(os.SCHED_OTHER, os.SCHED_FIFO, max(1, settings.realtime_priority - 1))
    sender = threading.Thread(target=_send_loop, args=(conn, outbox, samples, status, loop), name="servo-sender")
    sender.start()  # inherits this thread's SCHED_FIFO, below the servo thread
    conn.send(("started", realtime))
    try:
        _read_commands(conn, loop, outbox)
        reading.active = False  # a SIGTERM before this line is caught just below, after it is ignored
    except _ParentGone:
        pass
    finally:
        loop.stop()
        outbox.put(None)
        sender.join(2.0)


def _read_commands(conn: Connection, loop: ServoLoop, outbox: queue.SimpleQueue[tuple[Any, ...] | None]) -> None:
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        verb = message[0]
        if verb == "shutdown":
            return
        command_id, args = message[1], message[2:]
        future = getattr(loop, verb)(*args)
        future.add_done_callback(lambda done, command_id=command_id: outbox.put(("reply", command_id, done)))


def _send_loop(
    conn: Connection,
    outbox: queue.SimpleQueue[tuple[Any, ...] | None],
    samples: SampleRing,
    status: Callable[[], _Status],
    loop: ServoLoop,
) -> None:
    """The only writer of the pipe: events and replies as they come, samples and statistics in batches."""
    next_stats = 0.0
    with contextlib.suppress(OSError, BrokenPipeError):
        while True:
            try:
                item = outbox.get(timeout=SEND_INTERVAL_S)
            except queue.Empty:
                item = ()
            if item is None:
                return
            now = time.monotonic()
            batch = samples.drain()
            if batch or not item:
                conn.send(("samples", batch, status()))
            if now >= next_stats or (item and item[0] == "reply"):  # a command's answer comes with fresh figures
                next_stats = now + STATS_INTERVAL_S
                conn.send(("stats", loop.statistics()))
            if item:
                conn.send(_outgoing(item, status()))


def _outgoing(item: tuple[Any, ...], status: _Status) -> tuple[Any, ...]:
    if item[0] == "event":
        return ("event", item[1], status)
    _, command_id, done = item
    exc = done.exception()
    return ("reply", command_id, exc is None, done.result() if exc is None else exc, status)


class _CommandReading:
    """Whether the child still reads commands: SIGTERM interrupts only that, never the stop that follows it.

    The daemon's death ends the pipe and sends SIGTERM, in either order; a signal raised into the stop
    would leave the arm in servo mode. A plain flag: the handler runs on this thread between bytecodes.
    """

    def __init__(self) -> None:
        self.active = True


def _follow_parent(parent: int, reading: _CommandReading) -> None:
    """SIGTERM when the daemon dies (kill -9 included), raised as `_ParentGone` while commands are read."""

    def parent_gone(signum: int, frame: object) -> None:
        if reading.active:
            reading.active = False
            raise _ParentGone

    signal.signal(signal.SIGTERM, parent_gone)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the daemon, which stops this process in order
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:  # it died before the line above
        raise SystemExit(1)
