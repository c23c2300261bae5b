"""Blocking ARCS JSON-RPC client for the 125 Hz servo thread.

The servo thread must not depend on an event loop that planning or telemetry can keep busy, so it owns
this client and its own socket (TCP_NODELAY: a 200-byte servoJoint must leave at once, not wait for
Nagle). One call is in flight at a time; the wire rules, errors and result checks are those of
`aubo_types`, shared with the asyncio client. There is no automatic reconnect: a servo stream that loses
its controller must stop and say so, and the thread's owner decides when to `connect()` again.
Per call it does one send, usually one receive into a preallocated buffer, and one small JSON parse.
"""

from __future__ import annotations

import socket
import time
from collections import deque
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import Any, Self, TypeVar

import numpy as np

from harvestd.config import ArmConfig
from harvestd.drivers.aubo_types import (
    AuboConnectionError,
    AuboProtocolError,
    AuboTimeoutError,
    DriverHealth,
    RecentIds,
    Reply,
    RobotMode,
    SafetyMode,
    as_code,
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

_T = TypeVar("_T")
_RECV_SIZE = 1 << 16


class AuboSyncClient:
    """One blocking connection to an ARCS controller, one call at a time."""

    def __init__(
        self,
        host: str,
        port: int,
        robot: str = "rob1",
        timeout: float = 0.5,
        *,
        connect_timeout: float = 2.0,
        max_message_bytes: int = 1 << 20,
    ) -> None:
        if timeout <= 0 or connect_timeout <= 0:
            raise ValueError("timeouts must be positive")
        self.host, self.port, self.robot = host, port, robot
        self.timeout = timeout
        self._connect_timeout = connect_timeout
        self._max_message_bytes = max_message_bytes
        self._sock: socket.socket | None = None
        self._decoder = JsonStreamDecoder(max_message_bytes)
        self._inbox: deque[Any] = deque()
        self._buffer = bytearray(_RECV_SIZE)
        self._view = memoryview(self._buffer)
        self._next_id = 1
        self._abandoned = RecentIds()
        self._last_reply: float | None = None
        self._connects = self._timeouts = self._malformed = self._late = 0
        # Method names of the servo loop's calls, built once.
        prefix = f"{robot}."
        self._servo_joint = prefix + "MotionControl.servoJoint"
        self._stop_joint = prefix + "MotionControl.stopJoint"
        self._set_servo_mode = prefix + "MotionControl.setServoModeSelect"
        self._robot_mode = prefix + "RobotState.getRobotModeType"
        self._safety_mode = prefix + "RobotState.getSafetyModeType"
        self._joint_positions = prefix + "RobotState.getJointPositions"

    @classmethod
    def from_config(cls, arm: ArmConfig, timeout: float) -> AuboSyncClient:
        return cls(arm.host, arm.port, arm.robot_name, timeout, connect_timeout=arm.connect_timeout_s)

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def is_connected(self) -> bool:
        return self._sock is not None

    @property
    def health(self) -> DriverHealth:
        age = None if self._last_reply is None else time.monotonic() - self._last_reply
        return DriverHealth(
            self.is_connected, age, max(self._connects - 1, 0), self._timeouts, self._malformed, self._late
        )

    def connect(self) -> None:
        if self._sock is not None:
            return
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self._connect_timeout)
        except OSError as exc:
            raise AuboConnectionError(f"{self.address}: {os_error_text(exc)}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        self._decoder = JsonStreamDecoder(self._max_message_bytes)
        self._inbox.clear()
        self._connects += 1

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # --- calls ----------------------------------------------------------------------------------------------

    def call(self, method: str, params: Sequence[Any] = (), timeout: float | None = None) -> Any:
        """One request with its full method name; returns the raw result (RpcError for an error reply)."""
        sock = self._sock
        if sock is None:
            raise AuboConnectionError(f"{method}: not connected to {self.address}")
        request_id = self._next_id
        self._next_id += 1
        data = encode_request(request_id, method, params)
        limit = self.timeout if timeout is None else timeout
        try:
            sock.settimeout(limit)
            sock.sendall(data)
        except OSError as exc:
            self.close()
            raise AuboConnectionError(f"{method}: {self.address}: {os_error_text(exc)}") from None
        return result_of(method, self._await_reply(sock, request_id, method, limit))

    def _await_reply(self, sock: socket.socket, request_id: int, method: str, timeout: float) -> Reply:
        deadline = time.monotonic() + timeout
        while True:
            while self._inbox:
                reply = self._take_reply(request_id, method)
                if reply is not None:
                    return reply
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self._timeouts += 1
                self._abandoned.add(request_id)
                raise AuboTimeoutError(method, timeout)
            self._receive(sock, remaining, method)

    def _take_reply(self, request_id: int, method: str) -> Reply | None:
        """The next inbox item if it answers `request_id`; None for a late reply to an earlier call."""
        try:
            reply = parse_reply(self._inbox.popleft())
        except AuboProtocolError as exc:
            self._malformed += 1
            self._abandoned.add(request_id)
            raise AuboProtocolError(f"{method}: {exc}") from None
        self._last_reply = time.monotonic()
        if reply.id == request_id:
            return reply
        if reply.id is not None and self._abandoned.take(reply.id):
            self._late += 1
            return None
        self._malformed += 1
        self._abandoned.add(request_id)
        raise for_call(unmatched_reply_error(reply), method)

    def _receive(self, sock: socket.socket, wait: float, method: str) -> None:
        try:
            sock.settimeout(wait)
            count = sock.recv_into(self._buffer)
        except TimeoutError:
            return
        except OSError as exc:
            self.close()
            raise AuboConnectionError(f"{method}: {self.address}: {os_error_text(exc)}") from None
        if count == 0:
            self.close()
            raise AuboConnectionError(f"{method}: {self.address}: the controller closed the connection")
        try:
            self._inbox.extend(self._decoder.feed(self._view[:count]))
        except JsonStreamOverflow as exc:
            self._malformed += 1
            self.close()
            raise AuboProtocolError(f"{method}: {exc}; connection dropped") from None

    def _checked(self, method: str, params: Sequence[Any], check: Callable[[str, Any], _T]) -> _T:
        result = self.call(method, params)
        try:
            return check(method, result)
        except AuboProtocolError:
            self._malformed += 1
            raise

    # --- the servo loop's calls -----------------------------------------------------------------------------

    def servo_joint(
        self, q: Any, a: float = 0.0, v: float = 0.0, t: float = 0.008, lookahead_time: float = 0.05, gain: float = 150
    ) -> int:
        """One servo target; QueueFullWarning (code 2) is raised, never retried: the next tick supersedes it."""
        params = [
            joint_argument(q),
            finite_argument(a, "a"),
            finite_argument(v, "v"),
            finite_argument(t, "t"),
            finite_argument(lookahead_time, "lookahead_time"),
            finite_argument(gain, "gain"),
        ]
        return self._checked(self._servo_joint, params, as_code)

    def stop_joint(self, acc: float) -> int:
        return self._checked(self._stop_joint, [finite_argument(acc, "acc")], as_code)

    def set_servo_mode(self, mode: int) -> int:
        return self._checked(self._set_servo_mode, [int(mode)], as_code)

    def robot_mode(self) -> RobotMode:
        return self._checked(self._robot_mode, (), as_robot_mode)

    def safety_mode(self) -> SafetyMode:
        return self._checked(self._safety_mode, (), as_safety_mode)

    def joint_positions(self) -> np.ndarray:
        return self._checked(self._joint_positions, (), as_vector)
