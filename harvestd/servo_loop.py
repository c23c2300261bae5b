"""The 125 Hz servo stream: a dedicated real-time thread with its own controller connection.

Each tick, on an absolute deadline (`start + k * period`: sleep, then a short spin; a late tick is
counted, never carried into the next one), takes the active motion (a planned joint trajectory, or
hold), passes its sample through the ruckig `JointLimiter` and sends `servoJoint` with `t = period`,
followed in the same write by `getJointPositions` (and, when the mode poll is due, the safety and robot
mode queries): one round trip a tick instead of one per call, whose replies are then handled in order.
The thread never waits on perception, planning, telemetry or disk: commands reach it through a
`SimpleQueue` and each answers with a `concurrent.futures.Future` (the daemon awaits them with
`asyncio.wrap_future`); its samples go to non-blocking sinks (`SampleRing`) that others drain; its
events (phase entered, motion finished, fault, stopped) go to a callback that must not block.

Safety: when the controller stops answering (more than `servo.max_missed_replies` replies in a row
later than `servo.reply_timeout_s`), a call fails, or the robot or safety mode polled on this
connection (at `servo.state_poll_hz`, after the tick's target is out) leaves Running and
Normal/ReducedMode, the stream stops at once, a `ServoFault` is reported, and `stopJoint` goes out
as soon as the controller is reachable (reconnecting with backoff), then servo mode is left. No
target is sent again until the daemon calls `arm()`.

Why a thread and not an asyncio task: `benchmarks/bench_servo_timing.py` streamed 20 s per variant
(4 interleaved rounds) to the simulated controller in another process and timed each target's
arrival there against an ideal 8 ms grid: lateness median / p99 / max, and ticks later than one
period (skipped slots). 2 cores, other helpers' jobs running (load average 4-5), VM steal 0-2 %:

| variant (switch interval 0.5 ms in all) | idle | a pure-Python thread beside it |
|---|---|---|
| asyncio task on the daemon's `AuboRpcClient` | 0.80 / 5.5 / 7.6 ms, 48 late | 2.7 / 7.4 / 7.9 ms, 435 late |
| this thread, SCHED_OTHER | 0.23 / 5.0 / 7.5 ms, 46 late | 2.5 / 7.1 / 7.9 ms, 383 late |
| this thread, SCHED_FIFO 80 | 0.37 / 2.6 / 5.1 ms, 2 late | 0.48 / 4.1 / 5.7 ms, 1 late |

In the quietest rounds the FIFO thread reached 0.2 / 0.4 / 1.0 ms with none late. An event loop shares
its turn with every coroutine and epoll rounds its timeouts to milliseconds; the FIFO thread wakes on
its own deadline and waits at most one switch interval for the GIL, unless the thread holding the
GIL is itself preempted (on a loaded machine: what remains of its p99 above), so heavy work belongs
in another process.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import enum
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline

from harvestd.config import Config
from harvestd.control.limiter import JointLimiter, JointLimits, LimiterError
from harvestd.drivers.aubo_sync import Outcome, Replies, Request
from harvestd.drivers.aubo_types import (
    AuboCallError,
    AuboConnectionError,
    AuboError,
    AuboProtocolError,
    AuboTimeoutError,
    QueueFullWarning,
    RobotMode,
    RpcError,
    SafetyMode,
    ServoMode,
)
from harvestd.realtime import RealtimeStatus, configure_interpreter, make_current_thread_realtime, name_current_thread

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

SPIN_S = 0.0002  # sleep until this long before a deadline, then spin: time.sleep wakes ~50-100 us late
START_TOLERANCE_RAD = 0.02  # a trajectory must start this close to where the stream is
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


@dataclass(frozen=True)
class ServoSettings:
    period_s: float = 0.008
    reply_timeout_s: float = 0.024
    max_missed_replies: int = 2
    realtime_priority: int = 80
    switch_interval_s: float = 0.0005
    state_poll_hz: float = 10.0
    lookahead_s: float = 0.05
    gain: float = 150.0
    stop_acceleration: float = 10.0
    stop_timeout_s: float = 0.5  # the stop and mode calls after a fault wait this long for their reply
    reconnect_backoff_min_s: float = 0.1
    reconnect_backoff_max_s: float = 5.0
    heartbeat_timeout_s: float = 5.0  # `alive` turns false when no tick started for this long

    @classmethod
    def from_config(cls, config: Config) -> ServoSettings:
        servo, arm = config.servo, config.arm
        return cls(
            period_s=1.0 / servo.rate_hz,
            reply_timeout_s=servo.reply_timeout_s,
            max_missed_replies=servo.max_missed_replies,
            realtime_priority=servo.realtime_priority,
            switch_interval_s=servo.switch_interval_s,
            state_poll_hz=servo.state_poll_hz,
            lookahead_s=arm.servo_lookahead_s,
            gain=arm.servo_gain,
            stop_acceleration=arm.stop_acceleration,
            stop_timeout_s=arm.call_timeout_s,
            reconnect_backoff_min_s=arm.reconnect_backoff_min_s,
            reconnect_backoff_max_s=arm.reconnect_backoff_max_s,
            heartbeat_timeout_s=max(5.0, 2.0 * arm.connect_timeout_s),
        )


# --- what goes in ------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class StreamTrajectory:
    """A joint stream sampled every `dt` with a phase label per sample (the plan file's `trajectory`).

    Velocities and accelerations come from the C2 cubic spline through the samples, at rest at both
    ends: between two samples it has one constant jerk, so from each sample's state the limiter reaches
    the next one exactly one period later whenever that jerk is within limits, and a stream within
    limits passes unchanged. (Central differences are not consistent this way: they cost millimetres
    where a stream starts.)
    """

    q: FloatArray  # (n, 6)
    qd: FloatArray
    qdd: FloatArray
    phase: tuple[str, ...]
    dt: float

    @classmethod
    def from_samples(cls, q: ArrayLike, phase: Sequence[str] | None = None, dt: float = 0.008) -> StreamTrajectory:
        positions = np.array(q, dtype=float)
        if positions.ndim != 2 or positions.shape[1] != 6 or len(positions) < 1:
            raise ValueError(f"a trajectory is a list of 6-joint samples, got shape {positions.shape}")
        if not np.isfinite(positions).all():
            raise ValueError("a trajectory sample is not finite")
        labels = tuple(phase) if phase is not None else ("",) * len(positions)
        if len(labels) != len(positions):
            raise ValueError(f"{len(labels)} phase labels for {len(positions)} samples")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"trajectory dt must be positive, got {dt}")
        velocities, accelerations = _spline_derivatives(positions, dt)
        for array in (positions, velocities, accelerations):
            array.flags.writeable = False
        return cls(positions, velocities, accelerations, labels, float(dt))

    @classmethod
    def from_plan(cls, trajectory: Mapping[str, Any]) -> StreamTrajectory:
        """From the `trajectory` object of a plan file: `{"dt": 0.008, "q": [[...], ...], "phase": [...]}`."""
        return cls.from_samples(trajectory["q"], trajectory.get("phase"), float(trajectory.get("dt", 0.008)))

    def __len__(self) -> int:
        return len(self.q)

    @property
    def duration_s(self) -> float:
        return len(self.q) * self.dt


def _spline_derivatives(q: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    if len(q) < 2:
        return np.zeros_like(q), np.zeros_like(q)
    spline = CubicSpline(np.arange(len(q)) * dt, q, bc_type="clamped")
    t = np.arange(len(q)) * dt
    return spline(t, 1), spline(t, 2)


# --- what comes out ----------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ServoSample:
    """One tick as it went out: `q` measured after the send, `qd` the commanded stream's velocity, `q_cmd` sent."""

    t: float
    q: FloatArray
    qd: FloatArray
    q_cmd: FloatArray

    def to_json(self) -> dict[str, Any]:
        return {"t": self.t, "q": self.q.tolist(), "qd": self.qd.tolist(), "q_cmd": self.q_cmd.tolist()}


class SampleSink(Protocol):
    def offer(self, sample: ServoSample) -> None:
        """Take a sample without ever blocking (called on the servo thread)."""


class SampleRing:
    """A bounded buffer of servo samples: the servo thread appends, one consumer drains.

    `deque.append` and `popleft` are atomic, so neither side takes a lock; when the consumer falls
    behind, the oldest samples go and are counted.
    """

    def __init__(self, capacity: int = 1024) -> None:
        self._items: deque[ServoSample] = deque(maxlen=capacity)
        self.dropped = 0

    def offer(self, sample: ServoSample) -> None:
        if len(self._items) == self._items.maxlen:
            self.dropped += 1
        self._items.append(sample)

    def drain(self) -> list[ServoSample]:
        out = []
        with contextlib.suppress(IndexError):
            while True:
                out.append(self._items.popleft())
        return out


class SampleFanout:
    """Every sample to every sink registered (from any thread): the servo loop's observers."""

    def __init__(self) -> None:
        self._sinks: tuple[SampleSink, ...] = ()

    def add_sink(self, sink: SampleSink) -> None:
        self._sinks = (*self._sinks, sink)

    def subscribe(self, capacity: int = 1024) -> SampleRing:
        """A new ring that receives every sample from now on."""
        ring = SampleRing(capacity)
        self.add_sink(ring)
        return ring

    def _offer(self, sample: ServoSample) -> None:
        for sink in self._sinks:
            sink.offer(sample)


class FaultReason(enum.StrEnum):
    NO_REPLY = "no_reply"  # more than servo.max_missed_replies late replies in a row
    CONNECTION_LOST = "connection_lost"
    CALL_REFUSED = "call_refused"  # a negative return code or a JSON-RPC error
    PROTOCOL_ERROR = "protocol_error"  # a malformed reply
    SAFETY_MODE = "safety_mode"  # safety left Normal / ReducedMode
    ROBOT_MODE = "robot_mode"  # the robot left Running
    LIMITER = "limiter"  # ruckig refused a sample (a bug upstream)
    INTERNAL_ERROR = "internal_error"  # an unexpected exception in a tick (a bug): the arm is stopped


class ServoFault(Exception):
    """Why the stream stopped; also the exception of the futures it ended."""

    def __init__(self, reason: FaultReason, detail: str, t: float) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail
        self.t = t

    def __reduce__(self) -> tuple[type[ServoFault], tuple[FaultReason, str, float]]:
        return ServoFault, (self.reason, self.detail, self.t)  # across the servo process's pipe


class ServoStateError(RuntimeError):
    """A command that does not fit the loop's state (execute while not armed, a trajectory far from the arm)."""


@dataclass(frozen=True)
class Armed:
    t: float
    q: FloatArray


@dataclass(frozen=True)
class PhaseEntered:
    """The first sample of a new phase label has been sent (e.g. close the cutter at the first `cut`)."""

    motion_id: int
    phase: str
    index: int
    t: float


@dataclass(frozen=True)
class MotionFinished:
    motion_id: int
    t: float
    completed: bool  # False when held or disarmed before its last sample
    samples_sent: int


@dataclass(frozen=True)
class ArmStopped:
    """After a fault: stopJoint was acknowledged and servo mode left."""

    t: float


@dataclass(frozen=True)
class Disarmed:
    t: float


ServoEvent = Armed | PhaseEntered | MotionFinished | ServoFault | ArmStopped | Disarmed


# --- statistics --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LoopStats:
    """The rolling window's timing and the counters since start; `to_json` is the `loop` telemetry message."""

    rate_hz: float
    period_p50_ms: float
    period_p99_ms: float
    period_max_ms: float
    lateness_p50_ms: float
    lateness_p99_ms: float
    lateness_max_ms: float
    reply_p50_ms: float
    reply_p99_ms: float
    reply_max_ms: float
    missed: int  # deadlines skipped since start (a tick later than one period)
    late_replies: int  # replies later than servo.reply_timeout_s since start
    ticks: int
    realtime: str

    def to_json(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.__dataclass_fields__}


class RollingTiming:
    """Fixed-size rings of per-tick times (written by the servo thread, read by anyone).

    A reader may see one element being overwritten; that costs one sample of one window, never a lock on
    the servo thread.
    """

    def __init__(self, capacity: int) -> None:
        self._wake = np.zeros(capacity)
        self._lateness = np.zeros(capacity)
        self._reply = np.full(capacity, np.nan)
        self.ticks = 0
        self.missed = 0
        self.late_replies = 0

    def record(self, wake: float, lateness: float, reply: float | None) -> None:
        i = self.ticks % len(self._wake)
        self._wake[i] = wake
        self._lateness[i] = lateness
        self._reply[i] = np.nan if reply is None else reply
        self.ticks += 1

    def snapshot(self, realtime: str = "") -> LoopStats:
        n = min(self.ticks, len(self._wake))
        order = np.argsort(self._wake[:n]) if n else np.zeros(0, dtype=int)
        wake = self._wake[:n][order]
        periods = np.diff(wake) * 1000.0
        lateness = self._lateness[:n] * 1000.0
        replies = self._reply[:n]
        replies = replies[np.isfinite(replies)] * 1000.0
        span = wake[-1] - wake[0] if n > 1 else 0.0
        return LoopStats(
            rate_hz=float((n - 1) / span) if span > 0 else 0.0,
            period_p50_ms=_percentile(periods, 50),
            period_p99_ms=_percentile(periods, 99),
            period_max_ms=_percentile(periods, 100),
            lateness_p50_ms=_percentile(lateness, 50),
            lateness_p99_ms=_percentile(lateness, 99),
            lateness_max_ms=_percentile(lateness, 100),
            reply_p50_ms=_percentile(replies, 50),
            reply_p99_ms=_percentile(replies, 99),
            reply_max_ms=_percentile(replies, 100),
            missed=self.missed,
            late_replies=self.late_replies,
            ticks=self.ticks,
            realtime=realtime,
        )


def _percentile(values: FloatArray, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else 0.0


# --- the loop ----------------------------------------------------------------------------------------------


class _State(enum.Enum):
    DISARMED = "disarmed"
    ARMED = "armed"
    FAULTED = "faulted"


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


@dataclass
class _Motion:
    motion_id: int
    trajectory: StreamTrajectory
    future: concurrent.futures.Future[MotionFinished]
    index: int = 0
    phase: str | None = None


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
        self._limits = limits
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
        self._state = _State.DISARMED
        self._limiter: JointLimiter | None = None
        self._motion: _Motion | None = None
        self._braking = False
        self._rest_waiters: list[_Command] = []  # hold and disarm futures answered once at rest
        self._missed_replies = 0
        self._next_poll = 0.0
        self._stop_pending = False
        self._next_stop_attempt = 0.0
        self._stop_backoff = self.settings.reconnect_backoff_min_s
        self._q_measured = np.zeros(6)
        self._fault: ServoFault | None = None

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
        return self._state is _State.ARMED

    @property
    def fault(self) -> ServoFault | None:
        """The last fault, until the next successful `arm()`."""
        return self._fault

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
            if self._state is _State.ARMED:
                reply = self._stream_tick()
            elif self._stop_pending and wake >= self._next_stop_attempt:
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
        if self._state is _State.ARMED:
            command.future.set_result(self._limiter_q())
            return
        if self._stop_pending:
            self._try_stop()
            if self._stop_pending:
                raise ServoStateError("cannot arm: the arm has not acknowledged the stop after the last fault")
        now = time.monotonic()
        try:
            self._client.connect()
            with self._patience():
                robot, safety = self._client.robot_mode(), self._client.safety_mode()
                if robot is not RobotMode.RUNNING:
                    raise ServoFault(FaultReason.ROBOT_MODE, f"cannot arm: robot mode is {robot.value}", now)
                if not safety.allows_motion:
                    raise ServoFault(FaultReason.SAFETY_MODE, f"cannot arm: safety mode is {safety.value}", now)
                q = self._client.joint_positions()
                self._client.set_servo_mode(ServoMode.PLANNED)
        except AuboError as exc:
            raise _fault_for(exc, time.monotonic()) from None
        self._limiter = JointLimiter(self._limits, self.settings.period_s, q)
        self._q_measured = q
        self._state = _State.ARMED
        self._fault = None
        self._braking = False
        self._missed_replies = 0
        self._next_poll = now + 1.0 / self.settings.state_poll_hz
        self._emit(Armed(now, q.copy()))
        command.future.set_result(q.copy())

    def _on_execute(self, command: _Command) -> None:
        trajectory = command.trajectory
        assert trajectory is not None
        if self._state is not _State.ARMED:
            raise ServoStateError(f"cannot stream a trajectory: the servo loop is {self._state.value}")
        if self._motion is not None or self._braking:
            raise ServoStateError("cannot stream a trajectory: another motion is active")
        offset = float(np.max(np.abs(trajectory.q[0] - self._limiter_q())))
        if offset > START_TOLERANCE_RAD:
            raise ServoStateError(
                f"the trajectory starts {np.degrees(offset):.1f} degrees from the arm (at most "
                f"{np.degrees(START_TOLERANCE_RAD):.1f})"
            )
        self._motion = _Motion(command.motion_id, trajectory, command.future)

    def _on_hold(self, command: _Command) -> None:
        if self._state is not _State.ARMED:
            raise ServoStateError(f"cannot hold: the servo loop is {self._state.value}")
        self._end_motion(completed=False)
        self._braking = True
        self._rest_waiters.append(command)

    def _on_disarm(self, command: _Command) -> None:
        if self._state is not _State.ARMED:
            command.future.set_result(None)
            return
        self._on_hold(command)

    def _on_abort(self, command: _Command) -> None:
        if self._state is not _State.FAULTED:
            self._enter_fault(ServoFault(FaultReason.INTERNAL_ERROR, command.detail, time.monotonic()))
        command.future.set_result(None)

    # --- one tick while armed ------------------------------------------------------------------------------

    def _stream_tick(self) -> float | None:
        """Send this tick's target and its read-back in one batch; returns the reply time (None when missed)."""
        limiter = self._limiter
        assert limiter is not None
        try:
            q_cmd = self._next_target(limiter)
        except LimiterError as exc:
            self._enter_fault(ServoFault(FaultReason.LIMITER, str(exc), time.monotonic()))
            return None
        client = self._client
        servo = client.servo_joint_request(
            q_cmd, t=self.settings.period_s, lookahead_time=self.settings.lookahead_s, gain=self.settings.gain
        )
        joints = client.joint_positions_request()
        sent = time.monotonic()
        poll = _ModePoll(client.safety_mode_request(), client.robot_mode_request()) if sent >= self._next_poll else None
        replies = client.exchange(servo, joints, *(poll or ()))
        reply = self._servo_reply(replies[servo], sent)
        if self._state is not _State.ARMED:
            return None
        if reply is not None:
            self._read_back(replies, joints, poll, sent)
        self._offer(ServoSample(sent, self._q_measured.copy(), limiter.qd, q_cmd))
        if self._state is _State.ARMED:
            self._after_send(sent, limiter)
        return reply

    def _servo_reply(self, outcome: Outcome[int], sent: float) -> float | None:
        """The time from the send to servoJoint's reply; None when it was missed or refused."""
        try:
            outcome.result()
        except AuboTimeoutError as exc:  # the target went out and will most likely act: the stream moves on
            self._missed_reply(exc, sent)
            return None
        except QueueFullWarning:
            return _reply_time(outcome, sent)  # not taken; the next tick's target supersedes it
        except AuboError as exc:
            self._enter_fault(_fault_for(exc, sent))
            return None
        self._missed_replies = 0
        return _reply_time(outcome, sent)

    def _next_target(self, limiter: JointLimiter) -> FloatArray:
        motion = self._motion
        if motion is not None:
            i = motion.index
            trajectory = motion.trajectory
            return limiter.step_track(trajectory.q[i], trajectory.qd[i], trajectory.qdd[i])
        if self._braking:
            return limiter.step_stop()
        return limiter.step_track(limiter.q)

    def _after_send(self, sent: float, limiter: JointLimiter) -> None:
        """Events of the sample just sent: a new phase, the end of a motion, rest after a brake."""
        motion = self._motion
        if motion is not None:
            label = motion.trajectory.phase[motion.index]
            if label != motion.phase:
                motion.phase = label
                self._emit(PhaseEntered(motion.motion_id, label, motion.index, sent))
            motion.index += 1
            if motion.index == len(motion.trajectory):
                self._end_motion(completed=True)
        elif self._braking and limiter.at_rest:
            self._braking = False
            self._answer_rest_waiters()

    def _read_back(self, replies: Replies, joints: Request[FloatArray], poll: _ModePoll | None, sent: float) -> None:
        """Measured joints for the sample, then the mode poll when due: both asked right after the target."""
        try:
            self._q_measured = replies[joints].result()
        except AuboTimeoutError as exc:
            self._missed_reply(exc, sent)
            return
        except AuboError as exc:
            self._enter_fault(_fault_for(exc, sent))
            return
        if poll is not None:
            self._next_poll = sent + 1.0 / self.settings.state_poll_hz
            self._check_modes(replies, poll, sent)

    def _check_modes(self, replies: Replies, poll: _ModePoll, now: float) -> None:
        try:
            safety = replies[poll.safety].result()
            if not safety.allows_motion:
                self._enter_fault(ServoFault(FaultReason.SAFETY_MODE, f"safety mode is {safety.value}", now))
                return
            robot = replies[poll.robot].result()
            if robot is not RobotMode.RUNNING:
                self._enter_fault(ServoFault(FaultReason.ROBOT_MODE, f"robot mode is {robot.value}", now))
        except AuboTimeoutError as exc:
            self._missed_reply(exc, now)
        except AuboError as exc:
            self._enter_fault(_fault_for(exc, now))

    def _missed_reply(self, exc: AuboTimeoutError, now: float) -> None:
        self._timing.late_replies += 1
        self._missed_replies += 1
        if self._missed_replies > self.settings.max_missed_replies:
            detail = f"{self._missed_replies} replies in a row later than {self.settings.reply_timeout_s * 1000:.0f} ms"
            self._enter_fault(ServoFault(FaultReason.NO_REPLY, f"{detail} ({exc.method})", now))

    def _end_motion(self, completed: bool) -> None:
        motion, self._motion = self._motion, None
        if motion is None:
            return
        finished = MotionFinished(motion.motion_id, time.monotonic(), completed, motion.index)
        self._emit(finished)
        motion.future.set_result(finished)

    def _answer_rest_waiters(self) -> None:
        waiters, self._rest_waiters = self._rest_waiters, []
        for command in waiters:
            if command.verb == "disarm":
                self._leave_servo_mode(command)
            else:
                command.future.set_result(self._limiter_q())

    def _leave_servo_mode(self, command: _Command) -> None:
        try:
            with self._patience():
                self._client.set_servo_mode(ServoMode.OFF)
        except AuboError as exc:
            fault = _fault_for(exc, time.monotonic())
            self._enter_fault(fault)
            command.future.set_exception(fault)
            return
        self._state = _State.DISARMED
        self._emit(Disarmed(time.monotonic()))
        command.future.set_result(None)

    # --- faults --------------------------------------------------------------------------------------------

    def _enter_fault(self, fault: ServoFault) -> None:
        """Stop streaming now, tell everyone waiting, then get stopJoint through."""
        if self._state is _State.FAULTED:
            return
        self._state = _State.FAULTED
        self._fault = fault
        self._braking = False
        motion, self._motion = self._motion, None
        if motion is not None:
            motion.future.set_exception(fault)
        waiters, self._rest_waiters = self._rest_waiters, []
        for command in waiters:
            command.future.set_exception(fault)
        self._emit(fault)
        self._stop_pending = True
        self._stop_backoff = self.settings.reconnect_backoff_min_s
        self._try_stop()

    def _try_stop(self) -> None:
        """stopJoint, then leave servo mode; on failure try again after a growing pause (reconnecting)."""
        try:
            self._client.connect()
            with self._patience():
                self._client.stop_joint(self.settings.stop_acceleration)
                self._client.set_servo_mode(ServoMode.OFF)
        except AuboError as exc:
            if isinstance(exc, AuboProtocolError | AuboConnectionError):
                self._client.close()
            self._next_stop_attempt = time.monotonic() + self._stop_backoff
            self._stop_backoff = min(2.0 * self._stop_backoff, self.settings.reconnect_backoff_max_s)
            return
        self._stop_pending = False
        self._emit(ArmStopped(time.monotonic()))

    def _shut_down(self) -> None:
        """Leaving the thread: end what is pending, stop the arm if the stream was live, close the socket."""
        if self._state is _State.ARMED:
            moving = self._motion is not None or self._braking or not (self._limiter and self._limiter.at_rest)
            with contextlib.suppress(AuboError), self._patience():
                if moving:
                    self._client.stop_joint(self.settings.stop_acceleration)
                self._client.set_servo_mode(ServoMode.OFF)
        elif self._stop_pending:
            self._try_stop()
        self._state = _State.DISARMED
        stopped = ServoStateError("the servo loop stopped")
        if self._motion is not None:
            self._motion.future.set_exception(stopped)
            self._motion = None
        for command in [*self._rest_waiters, *_drain(self._commands)]:
            if not command.future.done():
                command.future.set_exception(stopped)
        self._rest_waiters = []
        self._client.close()

    # --- helpers -------------------------------------------------------------------------------------------

    def _limiter_q(self) -> FloatArray:
        assert self._limiter is not None
        return self._limiter.q

    @contextlib.contextmanager
    def _patience(self) -> Iterator[None]:
        """The longer reply timeout of calls outside the stream (arming, stopping)."""
        self._client.timeout = self.settings.stop_timeout_s
        try:
            yield
        finally:
            self._client.timeout = self.settings.reply_timeout_s


def _reply_time(outcome: Outcome[Any], sent: float) -> float | None:
    return None if outcome.replied_at is None else outcome.replied_at - sent


def _fault_for(exc: AuboError, now: float) -> ServoFault:
    if isinstance(exc, AuboTimeoutError):
        return ServoFault(FaultReason.NO_REPLY, str(exc), now)
    if isinstance(exc, AuboConnectionError):
        return ServoFault(FaultReason.CONNECTION_LOST, str(exc), now)
    if isinstance(exc, AuboCallError | RpcError):
        return ServoFault(FaultReason.CALL_REFUSED, str(exc), now)
    return ServoFault(FaultReason.PROTOCOL_ERROR, str(exc), now)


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
