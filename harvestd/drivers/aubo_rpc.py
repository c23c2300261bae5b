"""Asyncio client of the AUBO ARCS JSON-RPC controller (`docs/interfaces.md`), for all but the servo stream.

One TCP connection carries many calls at once: each request gets an id and a future, and one reader task
routes replies to them. Every call has a deadline, so a controller that stops answering costs a timeout,
never a hang. When the connection drops, the calls in flight fail with `AuboConnectionError` (none is
re-sent: a motion command must not run twice) and the reader reconnects with bounded exponential backoff;
`health` tells the daemon how the link is doing. The 125 Hz servo stream uses `aubo_sync` on its own socket.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import time
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import Any, Self, TypeVar

import numpy as np

from harvestd.config import ArmConfig
from harvestd.drivers.aubo_types import (
    AuboConnectionError,
    AuboError,
    AuboProtocolError,
    AuboStateError,
    AuboTimeoutError,
    DriverHealth,
    KinematicsParam,
    QueueFullWarning,
    RecentIds,
    Reply,
    RobotMode,
    SafetyMode,
    ServoMode,
    as_bool,
    as_code,
    as_int,
    as_kinematics,
    as_names,
    as_robot_mode,
    as_safety_mode,
    as_vector,
    encode_request,
    finite_argument,
    for_call,
    joint_argument,
    os_error_text,
    parse_reply,
    result_of,
    unmatched_reply_error,
)
from harvestd.drivers.json_stream import JsonStreamDecoder, JsonStreamOverflow

log = logging.getLogger(__name__)

_T = TypeVar("_T")
_READ_SIZE = 1 << 16
QUEUE_FULL_RETRY_DELAY_S = 0.05
STATE_POLL_S = 0.05
MOTION_POLL_S = 0.02

# Power-up: modes that only need waiting out on the way to Running.
_POWER_UP_TRANSIENT = {RobotMode.BOOTING, RobotMode.POWER_ON, RobotMode.BRAKE_RELEASING, RobotMode.POWER_OFFING}


class AuboRpcClient:
    """Typed calls to one robot of an ARCS controller over JSON-RPC/TCP."""

    def __init__(
        self,
        host: str,
        port: int,
        robot: str = "rob1",
        *,
        call_timeout: float = 0.5,
        connect_timeout: float = 2.0,
        backoff_min: float = 0.1,
        backoff_max: float = 5.0,
        max_message_bytes: int = 1 << 20,
    ) -> None:
        if not 0 < backoff_min <= backoff_max:
            raise ValueError(f"backoff: need 0 < backoff_min <= backoff_max, got {backoff_min}, {backoff_max}")
        if call_timeout <= 0 or connect_timeout <= 0:
            raise ValueError("timeouts must be positive")
        self.host, self.port, self.robot = host, port, robot
        self.call_timeout = call_timeout
        self._connect_timeout = connect_timeout
        self._backoff = (backoff_min, backoff_max)
        self._max_message_bytes = max_message_bytes
        self._ids = itertools.count(1)
        self._pending: dict[int, tuple[asyncio.Future[Reply], str]] = {}
        self._abandoned = RecentIds()
        self._writer: asyncio.StreamWriter | None = None
        self._link_task: asyncio.Task[None] | None = None
        self._connected = asyncio.Event()
        self._closed = True
        self._last_reply: float | None = None
        self._reconnects = self._timeouts = self._malformed = self._late = 0

    @classmethod
    def from_config(cls, arm: ArmConfig) -> AuboRpcClient:
        return cls(
            arm.host,
            arm.port,
            arm.robot_name,
            call_timeout=arm.call_timeout_s,
            connect_timeout=arm.connect_timeout_s,
            backoff_min=arm.reconnect_backoff_min_s,
            backoff_max=arm.reconnect_backoff_max_s,
        )

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def is_connected(self) -> bool:
        return self._writer is not None

    @property
    def health(self) -> DriverHealth:
        age = None if self._last_reply is None else time.monotonic() - self._last_reply
        return DriverHealth(self.is_connected, age, self._reconnects, self._timeouts, self._malformed, self._late)

    # --- lifecycle ----------------------------------------------------------------------------------------------

    async def connect(self) -> None:
        """One connection attempt; from then on the client keeps reconnecting until `close()`.

        A no-op while the client is already connected or reconnecting.
        """
        if self._link_task is not None:
            return
        reader = await self._open()
        self._closed = False
        self._link_task = asyncio.create_task(self._keep_link(reader), name=f"aubo-rpc {self.address}")
        self._link_task.add_done_callback(self._link_ended)

    async def connect_with_retries(self, retries: int) -> None:
        """Start-up: `retries` more attempts after the first, with backoff, then AuboConnectionError."""
        delay = self._backoff[0]
        for attempt in range(retries + 1):
            try:
                await self.connect()
                return
            except AuboConnectionError as exc:
                reason = exc
                log.info("connect attempt %d/%d failed: %s", attempt + 1, retries + 1, exc)
            if attempt < retries:
                await asyncio.sleep(delay)
                delay = min(2 * delay, self._backoff[1])
        attempts = f"{retries + 1} attempt{'s' if retries else ''}"
        raise AuboConnectionError(f"cannot reach the arm controller after {attempts}: {reason}")

    async def wait_connected(self, timeout: float) -> None:
        """Until the link is up (after a drop, the reader reconnects by itself)."""
        if self._closed:
            raise AuboConnectionError(f"{self.address}: client is closed")
        try:
            async with asyncio.timeout(timeout):
                await self._connected.wait()
        except TimeoutError:
            raise AuboConnectionError(f"{self.address}: still not connected after {timeout} s") from None

    async def close(self) -> None:
        self._closed = True
        task, self._link_task = self._link_task, None
        if task is not None:
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                current = asyncio.current_task()
                if current is not None and current.cancelling():
                    raise
        self._drop("client closed")

    async def __aenter__(self) -> Self:
        await self.connect()
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()

    # --- the link: reading, routing, reconnecting -----------------------------------------------------------

    async def _open(self) -> asyncio.StreamReader:
        try:
            async with asyncio.timeout(self._connect_timeout):
                reader, writer = await asyncio.open_connection(self.host, self.port)
        except TimeoutError:
            raise AuboConnectionError(f"{self.address}: no connection within {self._connect_timeout} s") from None
        except OSError as exc:
            raise AuboConnectionError(f"{self.address}: {os_error_text(exc)}") from None
        self._writer = writer
        self._connected.set()
        return reader

    async def _keep_link(self, reader: asyncio.StreamReader) -> None:
        while True:
            reason = await self._read_until_dropped(reader)
            log.warning("arm controller %s: %s; reconnecting", self.address, reason)
            self._drop(reason)
            reader = await self._reopen()

    async def _reopen(self) -> asyncio.StreamReader:
        delay = self._backoff[0]
        while True:
            await asyncio.sleep(delay)
            try:
                reader = await self._open()
            except AuboConnectionError as exc:
                log.info("reconnect failed: %s (next try in %.2f s)", exc, min(2 * delay, self._backoff[1]))
                delay = min(2 * delay, self._backoff[1])
                continue
            self._reconnects += 1
            log.warning("arm controller %s: reconnected", self.address)
            return reader

    async def _read_until_dropped(self, reader: asyncio.StreamReader) -> str:
        """Route replies until the connection ends; returns why it ended."""
        decoder = JsonStreamDecoder(self._max_message_bytes)
        while True:
            try:
                data = await reader.read(_READ_SIZE)
            except OSError as exc:
                return f"connection lost ({os_error_text(exc)})"
            if not data:
                return "the controller closed the connection"
            try:
                items = decoder.feed(data)
            except JsonStreamOverflow as exc:
                self._malformed += 1
                self._fail_pending(AuboProtocolError(f"{exc}; connection dropped"))
                return str(exc)
            for item in items:
                self._route(item)

    def _route(self, item: Any) -> None:
        try:
            reply = parse_reply(item)
        except AuboProtocolError as exc:
            # A reply nobody can be matched with: the calls waiting now cannot trust theirs to come.
            self._malformed += 1
            self._fail_pending(exc)
            return
        self._last_reply = time.monotonic()
        waiting = self._pending.pop(reply.id, None) if reply.id is not None else None
        if waiting is not None:
            future, _ = waiting
            if not future.done():
                future.set_result(reply)
        elif reply.id is not None and self._abandoned.take(reply.id):
            self._late += 1
        else:
            self._malformed += 1
            self._fail_pending(unmatched_reply_error(reply))

    def _fail_pending(self, cause: AuboError) -> None:
        pending, self._pending = self._pending, {}
        for request_id, (future, method) in pending.items():
            self._abandoned.add(request_id)
            if not future.done():
                future.set_exception(for_call(cause, method))

    def _drop(self, reason: str) -> None:
        self._connected.clear()
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.close()
        self._fail_pending(AuboConnectionError(f"{self.address}: {reason}"))

    def _link_ended(self, task: asyncio.Task[None]) -> None:
        """The reader only ends by close(); anything else is a bug that must not leave callers guessing."""
        if task.cancelled() or task.exception() is None:
            return
        log.error("arm controller link failed", exc_info=task.exception())
        self._closed = True
        self._link_task = None
        self._drop(f"driver link failed: {task.exception()!r}")

    # --- calls ----------------------------------------------------------------------------------------------------

    async def call(self, method: str, params: Sequence[Any] = (), *, timeout: float | None = None) -> Any:
        """One request with its full method name; returns the raw result (RpcError for an error reply)."""
        return result_of(method, await self._request(method, params, timeout))

    async def _request(self, method: str, params: Sequence[Any], timeout: float | None) -> Reply:
        writer = self._writer
        if writer is None:
            state = "closed" if self._closed else "reconnecting"
            raise AuboConnectionError(f"{method}: not connected to {self.address} ({state})")
        request_id = next(self._ids)
        data = encode_request(request_id, method, params)
        future: asyncio.Future[Reply] = asyncio.get_running_loop().create_future()
        self._pending[request_id] = (future, method)
        limit = self.call_timeout if timeout is None else timeout
        try:
            async with asyncio.timeout(limit) as deadline:
                writer.write(data)
                await writer.drain()
                return await future
        except TimeoutError:
            if not deadline.expired():
                raise
            self._timeouts += 1
            raise AuboTimeoutError(method, limit) from None
        except ConnectionError as exc:
            if isinstance(exc, AuboError):
                raise
            raise AuboConnectionError(f"{method}: {os_error_text(exc)}") from None
        finally:
            if self._pending.pop(request_id, None) is not None:
                self._abandoned.add(request_id)

    async def _checked(self, method: str, params: Sequence[Any], check: Callable[[str, Any], _T]) -> _T:
        result = await self.call(method, params)
        try:
            return check(method, result)
        except AuboProtocolError:
            self._malformed += 1
            raise

    async def _command(self, method: str, params: Sequence[Any] = (), queue_full_retries: int = 0) -> int:
        """A call that returns a code: 0 or a positive warning; errors raise, queue-full is retried."""
        retries = 0
        while True:
            try:
                return await self._checked(method, params, as_code)
            except QueueFullWarning:
                if retries >= queue_full_retries:
                    raise
            retries += 1
            await asyncio.sleep(QUEUE_FULL_RETRY_DELAY_S)

    def _method(self, service: str, name: str) -> str:
        return f"{self.robot}.{service}.{name}"

    # --- typed calls -----------------------------------------------------------------------------------------

    async def robot_names(self) -> tuple[str, ...]:
        return await self._checked("getRobotNames", (), as_names)

    async def power_on(self) -> int:
        return await self._command(self._method("RobotManage", "poweron"))

    async def startup(self) -> int:
        return await self._command(self._method("RobotManage", "startup"))

    async def power_off(self) -> int:
        return await self._command(self._method("RobotManage", "poweroff"))

    async def unlock_protective_stop(self) -> int:
        return await self._command(self._method("RobotManage", "setUnlockProtectiveStop"))

    async def robot_mode(self) -> RobotMode:
        return await self._checked(self._method("RobotState", "getRobotModeType"), (), as_robot_mode)

    async def safety_mode(self) -> SafetyMode:
        return await self._checked(self._method("RobotState", "getSafetyModeType"), (), as_safety_mode)

    async def joint_positions(self) -> np.ndarray:
        return await self._checked(self._method("RobotState", "getJointPositions"), (), as_vector)

    async def joint_speeds(self) -> np.ndarray:
        return await self._checked(self._method("RobotState", "getJointSpeeds"), (), as_vector)

    async def tcp_pose(self) -> np.ndarray:
        """Flange pose `[x, y, z, rx, ry, rz]`, ZYX Euler angles."""
        return await self._checked(self._method("RobotState", "getTcpPose"), (), as_vector)

    async def is_steady(self) -> bool:
        return await self._checked(self._method("RobotState", "isSteady"), (), as_bool)

    async def is_collision_occurred(self) -> bool:
        return await self._checked(self._method("RobotState", "isCollisionOccurred"), (), as_bool)

    async def move_joint(
        self,
        q: Any,
        a: float,
        v: float,
        blend_radius: float = 0.0,
        duration: float = 0.0,
        *,
        queue_full_retries: int = 3,
    ) -> int:
        params = [
            joint_argument(q),
            finite_argument(a, "a"),
            finite_argument(v, "v"),
            finite_argument(blend_radius, "blend_radius"),
            finite_argument(duration, "duration"),
        ]
        return await self._command(self._method("MotionControl", "moveJoint"), params, queue_full_retries)

    async def set_servo_mode(self, mode: int) -> int:
        return await self._command(self._method("MotionControl", "setServoModeSelect"), [int(mode)])

    async def servo_mode(self) -> int:
        """The current servo mode (compare with `ServoMode`); the controller may know modes it does not name."""
        return await self._checked(self._method("MotionControl", "getServoModeSelect"), (), as_int)

    async def servo_joint(
        self, q: Any, a: float = 0.0, v: float = 0.0, t: float = 0.008, lookahead_time: float = 0.05, gain: float = 150
    ) -> int:
        """One servo target; queue-full is raised, not retried (a late target is a stale one)."""
        params = [
            joint_argument(q),
            finite_argument(a, "a"),
            finite_argument(v, "v"),
            finite_argument(t, "t"),
            finite_argument(lookahead_time, "lookahead_time"),
            finite_argument(gain, "gain"),
        ]
        return await self._command(self._method("MotionControl", "servoJoint"), params)

    async def stop_joint(self, acc: float) -> int:
        return await self._command(self._method("MotionControl", "stopJoint"), [finite_argument(acc, "acc")])

    async def stop_move(self, quick: bool = True, all_tasks: bool = True) -> int:
        return await self._command(self._method("MotionControl", "stopMove"), [bool(quick), bool(all_tasks)])

    async def joint_max_speeds(self) -> np.ndarray:
        return await self._checked(self._method("RobotConfig", "getJointMaxSpeeds"), (), as_vector)

    async def joint_max_accelerations(self) -> np.ndarray:
        return await self._checked(self._method("RobotConfig", "getJointMaxAccelerations"), (), as_vector)

    async def kinematics_param(self, real: bool) -> KinematicsParam:
        return await self._checked(self._method("RobotConfig", "getKinematicsParam"), [bool(real)], as_kinematics)

    async def set_tool_digital_output(self, index: int, value: bool) -> int:
        return await self._command(self._method("IoControl", "setToolDigitalOutput"), [int(index), bool(value)])

    async def tool_digital_output(self, index: int) -> bool:
        return await self._checked(self._method("IoControl", "getToolDigitalOutput"), [int(index)], as_bool)

    # --- sequences --------------------------------------------------------------------------------------------

    async def power_up(self, timeout: float = 30.0) -> tuple[RobotMode, ...]:
        """Power on and release the brakes: poweron -> Idle -> startup -> Running; returns the modes seen.

        Refuses (AuboStateError) while a safety stop is active or in a mode power-up cannot leave, and names
        the mode it got stuck in when Running does not come within `timeout`.
        """
        safety = await self.safety_mode()
        if not safety.allows_motion:
            raise AuboStateError(f"cannot power up: safety mode is {safety}")
        deadline = time.monotonic() + timeout
        seen: list[RobotMode] = []
        actions = {RobotMode.POWER_OFF: self.power_on, RobotMode.IDLE: self.startup}
        acted: set[RobotMode] = set()
        while True:
            mode = await self.robot_mode()
            if not seen or seen[-1] != mode:
                seen.append(mode)
            if mode is RobotMode.RUNNING:
                return tuple(seen)
            if mode in actions:
                if mode not in acted:  # sent once: the mode may lag the command by a poll or two
                    acted.add(mode)
                    await actions[mode]()
            elif mode not in _POWER_UP_TRANSIENT:
                raise AuboStateError(f"cannot power up from mode {mode}")
            if time.monotonic() > deadline:
                safety = await self.safety_mode()
                raise AuboStateError(f"power-up stuck in mode {mode} (safety {safety}) after {timeout} s")
            await asyncio.sleep(STATE_POLL_S)

    async def move_joint_and_wait(
        self, q: Any, a: float, v: float, timeout: float, *, tolerance: float = 1e-3
    ) -> float:
        """moveJoint, then poll until the arm is steady at `q` (within `tolerance` rad); returns seconds taken.

        A stop on the way (safety stop, mode change) is an AuboStateError at once, not a wait until timeout.
        If the wait fails or is cancelled, the arm is told to stop (best effort) before the error goes on.
        """
        target = np.asarray(joint_argument(q))
        start = time.monotonic()
        await self.move_joint(target, a, v)
        try:
            while True:
                if await self.is_steady():
                    error = float(np.max(np.abs(await self.joint_positions() - target)))
                    if error <= tolerance:
                        return time.monotonic() - start
                    await self._require_motion_allowed("moveJoint stopped")
                if time.monotonic() - start > timeout:
                    raise AuboStateError(f"moveJoint did not reach its target within {timeout} s")
                await asyncio.sleep(MOTION_POLL_S)
        except (AuboError, asyncio.CancelledError):
            with contextlib.suppress(AuboError):
                await self.stop_move(quick=True, all_tasks=True)
            raise

    async def home(self, q_home: Any, *, speed: float, acceleration: float, timeout: float | None = None) -> float:
        """Leave servo mode and moveJoint to `q_home`; returns seconds taken (AuboStateError if it cannot)."""
        await self._require_motion_allowed("cannot home")
        if await self.servo_mode() != ServoMode.OFF:
            await self.set_servo_mode(ServoMode.OFF)
        target = np.asarray(joint_argument(q_home, "q_home"))
        if timeout is None:
            distance = float(np.max(np.abs(target - await self.joint_positions())))
            timeout = 5.0 + 2.0 * (distance / speed + 2.0 * speed / acceleration)
        return await self.move_joint_and_wait(target, acceleration, speed, timeout)

    async def _require_motion_allowed(self, what: str) -> None:
        mode, safety = await self.robot_mode(), await self.safety_mode()
        if mode is not RobotMode.RUNNING or not safety.allows_motion:
            raise AuboStateError(f"{what}: robot mode {mode}, safety mode {safety}")
