"""The 125 Hz servo thread: on an absolute deadline it sends `ServoCore`'s target and read-back in one write.

Other threads talk to it by commands answered with futures; samples go to non-blocking sinks and events
to a callback that must not block. `docs/servo.md` walks through a tick.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from harvestd.control.limiter import JointLimits
from harvestd.drivers.aubo_sync import Replies, Request
from harvestd.drivers.aubo_types import (
    AuboConnectionError,
    AuboError,
    AuboProtocolError,
    RobotMode,
    SafetyMode,
    ServoMode,
)
from harvestd.servo.core import Reading, ServoCore, Tick, arming_refusal, fault_for
from harvestd.servo.messages import (
    ArmStopped,
    FaultReason,
    MotionFinished,
    ServoEvent,
    ServoFault,
    ServoStateError,
)
from harvestd.servo.realtime import (
    RealtimeStatus,
    configure_interpreter,
    make_current_thread_realtime,
    name_current_thread,
)
from harvestd.servo.samples import SampleFanout
from harvestd.servo.settings import ServoSettings
from harvestd.servo.statistics import LoopStats, RollingTiming
from harvestd.servo.trajectory import StreamTrajectory

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

SPIN_S = 0.0002  # sleep until this long before a deadline, then spin: time.sleep wakes ~50-100 us late
STATS_WINDOW_S = 1.0  # the rolling window of the statistics: each 1 Hz `loop` message covers the last second


class ServoClient(Protocol):
    """What the loop needs of `harvestd.drivers.aubo_sync.AuboSyncClient`: blocking calls, and each tick's
    calls as one batch (`exchange`)."""

    timeout: float

    def connect(self) -> None: ...
    def close(self) -> None: ...
    def exchange(self, *requests: Request[Any], timeout: float | None = None) -> Replies: ...
    def servo_joint_request(
        self, q: Any, a: float = 0.0, v: float = 0.0, t: float = 0.008, lookahead_time: float = 0.05, gain: float = 150
    ) -> Request[int]: ...
    def joint_positions_request(self) -> Request[FloatArray]: ...
    def safety_mode_request(self) -> Request[SafetyMode]: ...
    def robot_mode_request(self) -> Request[RobotMode]: ...
    def stop_joint(self, acc: float) -> int: ...
    def set_servo_mode(self, mode: int) -> int: ...
    def robot_mode(self) -> RobotMode: ...
    def safety_mode(self) -> SafetyMode: ...
    def joint_positions(self) -> FloatArray: ...


@dataclass
class _Command:
    verb: str  # arm, execute, hold, disarm, abort, shutdown
    future: concurrent.futures.Future[Any] = field(default_factory=concurrent.futures.Future)
    trajectory: StreamTrajectory | None = None
    motion_id: int = 0
    detail: str = ""


class _ModePoll(NamedTuple):
    """The mode queries of a poll tick, batched after its target: safety first, as it is checked first."""

    safety: Request[SafetyMode]
    robot: Request[RobotMode]


class ServoLoop(SampleFanout):
    """Owns the servo thread and its controller connection; every other thread talks to it by commands.

    Events go to `on_event` (called on the servo thread: it must not block, e.g. `call_soon_threadsafe`),
    or, without one, to the `events` queue for the owner to drain.
    """

    def __init__(
        self,
        client: ServoClient,
        limits: JointLimits,
        settings: ServoSettings | None = None,
        on_event: Callable[[ServoEvent], None] | None = None,
    ) -> None:
        super().__init__()
        self.settings = settings or ServoSettings()
        self._client = client
        self.events: queue.SimpleQueue[ServoEvent] = queue.SimpleQueue()
        self._emit = on_event or self.events.put
        self._commands: queue.SimpleQueue[_Command] = queue.SimpleQueue()
        self._timing = RollingTiming(max(2, round(STATS_WINDOW_S / self.settings.period_s)))
        self._thread: threading.Thread | None = None
        self._started: concurrent.futures.Future[RealtimeStatus] = concurrent.futures.Future()
        self._realtime = RealtimeStatus("SCHED_OTHER", 0, "not started")
        self._heartbeat = 0.0
        self._next_motion_id = 0
        self._motion_id_lock = threading.Lock()
        # Owned by the servo thread from here on.
        self._core = ServoCore(limits, self.settings)
        self._motion: concurrent.futures.Future[MotionFinished] | None = None  # the core's active motion
        self._rest_waiters: list[_Command] = []  # hold and disarm futures answered once at rest

    # --- lifecycle (any thread) ----------------------------------------------------------------------------

    def start(self, timeout: float = 10.0) -> RealtimeStatus:
        """Start the thread and connect; returns how it is scheduled. Connection errors raise here."""
        if self._thread is not None:
            raise ServoStateError("the servo loop is already started")
        configure_interpreter(self.settings.switch_interval_s)
        self._thread = threading.Thread(target=self._run, name="servo-loop", daemon=True)
        self._thread.start()
        return self._started.result(timeout)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop streaming (brake, leave servo mode), close the connection and join the thread."""
        thread = self._thread
        if thread is None or not thread.is_alive():
            return
        self._commands.put(_Command("shutdown"))
        thread.join(timeout)

    def __enter__(self) -> ServoLoop:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- commands (any thread; each returns a future the servo thread answers) -----------------------------

    def arm(self) -> concurrent.futures.Future[FloatArray]:
        """Enter servo mode and hold where the arm is; the result is the measured joint vector."""
        return self._send(_Command("arm"))

    def execute(self, trajectory: StreamTrajectory) -> concurrent.futures.Future[MotionFinished]:
        """Stream `trajectory`; resolves when its last sample is out (or it was held, or the stream faulted)."""
        if abs(trajectory.dt - self.settings.period_s) > 1e-9:
            raise ValueError(f"trajectory dt {trajectory.dt} s is not the servo period {self.settings.period_s} s")
        with self._motion_id_lock:
            self._next_motion_id += 1
            motion_id = self._next_motion_id
        return self._send(_Command("execute", trajectory=trajectory, motion_id=motion_id))

    def hold(self) -> concurrent.futures.Future[FloatArray]:
        """Abandon the active motion, brake within the limits and hold; resolves at rest with the held q."""
        return self._send(_Command("hold"))

    def disarm(self) -> concurrent.futures.Future[None]:
        """Brake to rest and leave servo mode (before a moveJoint, say)."""
        return self._send(_Command("disarm"))

    def abort(self, detail: str) -> concurrent.futures.Future[None]:
        """Stop the arm as a fault (`internal_error`): a consumer of the stream failed and cannot be trusted."""
        return self._send(_Command("abort", detail=detail))

    def _send(self, command: _Command) -> concurrent.futures.Future[Any]:
        thread = self._thread
        if thread is not None and thread.is_alive():
            self._commands.put(command)
        if thread is None or not thread.is_alive():  # not running, or it ended before it took the command
            with contextlib.suppress(concurrent.futures.InvalidStateError):
                command.future.set_exception(ServoStateError("the servo loop is not running"))
        return command.future

    # --- observation (any thread) --------------------------------------------------------------------------

    def statistics(self) -> LoopStats:
        return self._timing.snapshot(self._realtime.describe())

    @property
    def realtime(self) -> RealtimeStatus:
        return self._realtime

    @property
    def armed(self) -> bool:
        return self._core.armed

    @property
    def fault(self) -> ServoFault | None:
        """The last fault, until the next successful `arm()`."""
        return self._core.fault

    @property
    def alive(self) -> bool:
        """The thread runs and ticked recently: what the systemd watchdog asks before it is fed."""
        thread = self._thread
        return (
            thread is not None
            and thread.is_alive()
            and time.monotonic() - self._heartbeat < self.settings.heartbeat_timeout_s
        )

    # --- the servo thread ----------------------------------------------------------------------------------

    def _run(self) -> None:
        name_current_thread("harvestd-servo")
        self._realtime = make_current_thread_realtime(self.settings.realtime_priority)
        try:
            self._client.timeout = self.settings.reply_timeout_s
            self._client.connect()
        except AuboError as exc:
            self._started.set_exception(exc)
            return
        self._heartbeat = time.monotonic()
        self._started.set_result(self._realtime)
        try:
            self._tick_until_shutdown()
        except Exception as exc:  # a bug must stop the arm and say why, not kill the thread silently
            log.exception("servo loop: unexpected error in a tick")
            self._enter_fault(ServoFault(FaultReason.INTERNAL_ERROR, f"{type(exc).__name__}: {exc}", time.monotonic()))
        finally:
            self._shut_down()

    def _tick_until_shutdown(self) -> None:
        period = self.settings.period_s
        origin = time.monotonic()
        k = 0
        while True:
            k += 1
            deadline = origin + k * period
            _sleep_until(deadline)
            wake = time.monotonic()
            self._heartbeat = wake
            behind = int((wake - deadline) // period)
            if behind > 0:  # whole periods slept through: skip their slots, never drift
                self._timing.missed += behind
                k += behind
            if not self._apply_commands():
                return
            reply: float | None = None
            tick = self._core.step(time.monotonic())
            if tick.fault is not None:
                self._faulted(tick.fault)
            elif tick.target is not None:
                reply = self._stream(tick)
            elif tick.stop:
                self._try_stop()
            self._timing.record(wake, wake - deadline, reply)

    def _apply_commands(self) -> bool:
        while True:
            try:
                command = self._commands.get_nowait()
            except queue.Empty:
                return True
            if command.verb == "shutdown":
                return False
            handler = getattr(self, f"_on_{command.verb}")
            try:
                handler(command)
            except (ServoFault, ServoStateError) as exc:
                command.future.set_exception(exc)

    def _on_arm(self, command: _Command) -> None:
        core = self._core
        if core.armed:
            command.future.set_result(core.q)
            return
        if core.stop_pending:
            self._try_stop()
            if core.stop_pending:
                raise ServoStateError("cannot arm: the arm has not acknowledged the stop after the last fault")
        now = time.monotonic()
        try:
            self._client.connect()
            with self._patience():
                refusal = arming_refusal(self._client.robot_mode(), self._client.safety_mode(), now)
                if refusal is not None:
                    raise refusal
                q = self._client.joint_positions()
                self._client.set_servo_mode(ServoMode.PLANNED)
        except AuboError as exc:
            raise fault_for(exc, time.monotonic()) from None
        self._emit(core.arm(now, q))
        command.future.set_result(q.copy())

    def _on_execute(self, command: _Command) -> None:
        assert command.trajectory is not None
        self._core.execute(command.motion_id, command.trajectory)
        self._motion = command.future

    def _on_hold(self, command: _Command) -> None:
        finished = self._core.hold(time.monotonic())
        if finished is not None:
            self._emit(finished)
            self._finish_motion(finished)
        self._rest_waiters.append(command)

    def _on_disarm(self, command: _Command) -> None:
        if not self._core.armed:
            command.future.set_result(None)
            return
        self._on_hold(command)

    def _on_abort(self, command: _Command) -> None:
        self._enter_fault(ServoFault(FaultReason.INTERNAL_ERROR, command.detail, time.monotonic()))
        command.future.set_result(None)

    # --- one tick while armed ------------------------------------------------------------------------------

    def _stream(self, tick: Tick) -> float | None:
        """Send the tick's target and its read-back in one batch, then act on the core's reading of the replies."""
        client = self._client
        servo = client.servo_joint_request(
            tick.target, t=self.settings.period_s, lookahead_time=self.settings.lookahead_s, gain=self.settings.gain
        )
        joints = client.joint_positions_request()
        sent = time.monotonic()
        poll = _ModePoll(client.safety_mode_request(), client.robot_mode_request()) if tick.poll else None
        replies = client.exchange(servo, joints, *(poll or ()))
        modes = None if poll is None else (replies[poll.safety], replies[poll.robot])
        decision = self._core.receive(Reading(sent, replies[servo], replies[joints], modes), time.monotonic())
        self._timing.late_replies += decision.late_replies
        if decision.fault is not None:
            self._faulted(decision.fault)
        if decision.sample is not None:
            self._offer(decision.sample)
        for event in decision.events:
            self._emit(event)
        if decision.finished is not None:
            self._finish_motion(decision.finished)
        if decision.at_rest:
            self._answer_rest_waiters()
        return decision.reply_s

    def _finish_motion(self, finished: MotionFinished) -> None:
        future, self._motion = self._motion, None
        if future is not None:
            future.set_result(finished)

    def _answer_rest_waiters(self) -> None:
        waiters, self._rest_waiters = self._rest_waiters, []
        for command in waiters:
            if command.verb == "disarm":
                self._leave_servo_mode(command)
            else:
                command.future.set_result(self._core.q)

    def _leave_servo_mode(self, command: _Command) -> None:
        try:
            with self._patience():
                self._client.set_servo_mode(ServoMode.OFF)
        except AuboError as exc:
            fault = fault_for(exc, time.monotonic())
            self._enter_fault(fault)
            command.future.set_exception(fault)
            return
        self._emit(self._core.disarmed(time.monotonic()))
        command.future.set_result(None)

    # --- faults --------------------------------------------------------------------------------------------

    def _enter_fault(self, fault: ServoFault) -> None:
        if self._core.enter_fault(fault):
            self._faulted(fault)

    def _faulted(self, fault: ServoFault) -> None:
        """The core stopped streaming: tell everyone waiting, then get stopJoint through."""
        motion, self._motion = self._motion, None
        if motion is not None:
            motion.set_exception(fault)
        waiters, self._rest_waiters = self._rest_waiters, []
        for command in waiters:
            command.future.set_exception(fault)
        self._emit(fault)
        self._try_stop()

    def _try_stop(self) -> None:
        """stopJoint, then leave servo mode; on failure the core says when to try again (reconnecting)."""
        try:
            self._client.connect()
            with self._patience():
                self._client.stop_joint(self.settings.stop_acceleration)
                self._client.set_servo_mode(ServoMode.OFF)
        except AuboError as exc:
            if isinstance(exc, AuboProtocolError | AuboConnectionError):
                self._client.close()
            self._core.stop_failed(time.monotonic())
            return
        self._core.stop_acknowledged()
        self._emit(ArmStopped(time.monotonic()))

    def _shut_down(self) -> None:
        """Leaving the thread: end what is pending, stop the arm if the stream was live, close the socket."""
        core = self._core
        if core.armed:
            moving = core.moving
            with contextlib.suppress(AuboError), self._patience():
                if moving:
                    self._client.stop_joint(self.settings.stop_acceleration)
                self._client.set_servo_mode(ServoMode.OFF)
        elif core.stop_pending:
            self._try_stop()
        core.close()
        stopped = ServoStateError("the servo loop stopped")
        if self._motion is not None:
            self._motion.set_exception(stopped)
            self._motion = None
        for command in [*self._rest_waiters, *_drain(self._commands)]:
            if not command.future.done():
                command.future.set_exception(stopped)
        self._rest_waiters = []
        self._client.close()

    @contextlib.contextmanager
    def _patience(self) -> Iterator[None]:
        """The longer reply timeout of calls outside the stream (arming, stopping)."""
        self._client.timeout = self.settings.stop_timeout_s
        try:
            yield
        finally:
            self._client.timeout = self.settings.reply_timeout_s


def _sleep_until(deadline: float) -> None:
    remaining = deadline - time.monotonic() - SPIN_S
    if remaining > 0:
        time.sleep(remaining)
    while time.monotonic() < deadline:
        pass


def _drain(commands: queue.SimpleQueue[_Command]) -> list[_Command]:
    out = []
    with contextlib.suppress(queue.Empty):
        while True:
            out.append(commands.get_nowait())
    return out
