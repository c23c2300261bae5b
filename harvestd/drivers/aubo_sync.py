"""Blocking ARCS JSON-RPC client for the 125 Hz servo thread.

The servo thread must not depend on an event loop that planning or telemetry can keep busy, so it owns
this client and its own socket (TCP_NODELAY: a 200-byte servoJoint must leave at once, not wait for
Nagle). One exchange is in flight at a time: a batch of requests written back to back in one send (one
TCP segment), whose replies are then taken by id, in whatever order they come, until one deadline. A
servo tick asks up to four things (servoJoint, getJointPositions, the two modes): four round trips in
a row would take a large share of the 8 ms period, one batch costs one (`bench_driver_rtt.py`).
A single call is a batch of one. The wire rules, errors and result checks are those of `aubo_types`,
shared with the asyncio client. There is no automatic reconnect: a servo stream that loses its
controller must stop and say so, and the thread's owner decides when to `connect()` again.
Per exchange it does one send, usually one receive into a preallocated buffer, and one small JSON parse
per reply.
"""

from __future__ import annotations

import socket
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Generic, Self, TypeVar, cast

import numpy as np

from harvestd.config import ArmConfig
from harvestd.drivers.aubo_types import (
    AuboConnectionError,
    AuboError,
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


def _unchecked(method: str, result: Any) -> Any:
    return result


@dataclass(frozen=True, eq=False, slots=True)
class Request(Generic[_T]):
    """One call ready to go: full method name, positional params, and the check its result must pass.

    Built by the client's `*_request` methods, which check the arguments, so that a bad target raises
    before anything of its batch is sent. Compared by identity: it is the key of its outcome in `Replies`.
    """

    method: str
    params: Sequence[Any]
    check: Callable[[str, Any], _T]


@dataclass(frozen=True, slots=True)
class Outcome(Generic[_T]):
    """What became of one call of a batch: its checked value or its error, and when its reply was taken.

    `result()` returns the value or raises what the single call would have raised, so that a caller
    handles a batched call exactly as a blocking one (e.g. `QueueFullWarning` stays its own error).
    """

    method: str
    value: _T | None
    error: AuboError | None
    replied_at: float | None  # time.monotonic() when its reply was taken; None when none came

    def result(self) -> _T:
        if self.error is not None:
            raise self.error
        return cast(_T, self.value)


class Replies:
    """The outcomes of one exchange, each looked up by the request that asked for it."""

    def __init__(self, outcomes: dict[Request[Any], Outcome[Any]]) -> None:
        self._outcomes = outcomes

    def __getitem__(self, request: Request[_T]) -> Outcome[_T]:
        return cast(Outcome[_T], self._outcomes[request])


class AuboSyncClient:
    """One blocking connection to an ARCS controller, one exchange (a call or a batch) at a time."""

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

    # --- exchanges ------------------------------------------------------------------------------------------

    def call(self, method: str, params: Sequence[Any] = (), timeout: float | None = None) -> Any:
        """One request with its full method name; returns the raw result (RpcError for an error reply)."""
        request = Request(method, params, _unchecked)
        return self.exchange(request, timeout=timeout)[request].result()

    def exchange(self, *requests: Request[Any], timeout: float | None = None) -> Replies:
        """Send `requests` in one write, then take their replies by id until `timeout` after the send.

        Never raises an `AuboError`: each call's own error is in its outcome. When the stream fails (the
        connection is lost, a reply is malformed or answers no call), every call still waiting gets that
        error, named after it; when the deadline passes, every call still waiting times out. Either way
        their ids are abandoned, so that a reply coming later is counted late, never taken as hostile.
        """
        if len({id(request) for request in requests}) != len(requests):
            raise ValueError("the same request twice in one batch")
        limit = self.timeout if timeout is None else timeout
        waiting: dict[int, Request[Any]] = {}
        for request in requests:
            waiting[self._next_id] = request
            self._next_id += 1
        data = b"".join(encode_request(i, request.method, request.params) for i, request in waiting.items())
        outcomes: dict[Request[Any], Outcome[Any]] = {}
        sock = self._sock
        if sock is None:
            self._fail(waiting, outcomes, AuboConnectionError(f"not connected to {self.address}"))
            return Replies(outcomes)
        try:
            sock.settimeout(limit)
            sock.sendall(data)
        except OSError as exc:
            self.close()
            self._fail(waiting, outcomes, AuboConnectionError(f"{self.address}: {os_error_text(exc)}"))
            return Replies(outcomes)
        deadline = time.monotonic() + limit
        try:
            while True:
                self._take_replies(waiting, outcomes)
                if not waiting:
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self._time_out(waiting, outcomes, limit)
                    break
                self._receive(sock, remaining)
        except AuboError as cause:  # no later reply on this stream can be trusted to answer this batch
            self._fail(waiting, outcomes, cause)
        return Replies(outcomes)

    def _take_replies(self, waiting: dict[int, Request[Any]], outcomes: dict[Request[Any], Outcome[Any]]) -> None:
        """Settle the waiting calls the inbox answers; drop late replies to abandoned calls; raise on any other."""
        while waiting and self._inbox:
            try:
                reply = parse_reply(self._inbox.popleft())
            except AuboProtocolError:
                self._malformed += 1
                raise
            now = self._last_reply = time.monotonic()
            request = waiting.pop(reply.id, None) if reply.id is not None else None
            if request is not None:
                outcomes[request] = self._outcome(request, reply, now)
            elif reply.id is not None and self._abandoned.take(reply.id):
                self._late += 1
            else:
                self._malformed += 1
                raise unmatched_reply_error(reply)

    def _outcome(self, request: Request[_T], reply: Reply, replied_at: float) -> Outcome[_T]:
        try:
            value = request.check(request.method, result_of(request.method, reply))
        except AuboProtocolError as exc:
            self._malformed += 1
            return Outcome(request.method, None, exc, replied_at)
        except AuboError as exc:
            return Outcome(request.method, None, exc, replied_at)
        return Outcome(request.method, value, None, replied_at)

    def _time_out(
        self, waiting: dict[int, Request[Any]], outcomes: dict[Request[Any], Outcome[Any]], timeout: float
    ) -> None:
        for request_id, request in waiting.items():
            self._timeouts += 1
            self._abandoned.add(request_id)
            outcomes[request] = Outcome(request.method, None, AuboTimeoutError(request.method, timeout), None)
        waiting.clear()

    def _fail(
        self, waiting: dict[int, Request[Any]], outcomes: dict[Request[Any], Outcome[Any]], cause: AuboError
    ) -> None:
        for request_id, request in waiting.items():
            self._abandoned.add(request_id)
            outcomes[request] = Outcome(request.method, None, for_call(cause, request.method), None)
        waiting.clear()

    def _receive(self, sock: socket.socket, wait: float) -> None:
        try:
            sock.settimeout(wait)
            count = sock.recv_into(self._buffer)
        except TimeoutError:
            return
        except OSError as exc:
            self.close()
            raise AuboConnectionError(f"{self.address}: {os_error_text(exc)}") from None
        if count == 0:
            self.close()
            raise AuboConnectionError(f"{self.address}: the controller closed the connection")
        try:
            self._inbox.extend(self._decoder.feed(self._view[:count]))
        except JsonStreamOverflow as exc:
            self._malformed += 1
            self.close()
            raise AuboProtocolError(f"{exc}; connection dropped") from None

    def _single(self, request: Request[_T]) -> _T:
        return self.exchange(request)[request].result()

    # --- the servo loop's calls, as requests to batch -------------------------------------------------------

    def servo_joint_request(
        self, q: Any, a: float = 0.0, v: float = 0.0, t: float = 0.008, lookahead_time: float = 0.05, gain: float = 150
    ) -> Request[int]:
        """One servo target; QueueFullWarning (code 2) is raised, never retried: the next tick supersedes it."""
        params = [
            joint_argument(q),
            finite_argument(a, "a"),
            finite_argument(v, "v"),
            finite_argument(t, "t"),
            finite_argument(lookahead_time, "lookahead_time"),
            finite_argument(gain, "gain"),
        ]
        return Request(self._servo_joint, params, as_code)

    def stop_joint_request(self, acc: float) -> Request[int]:
        return Request(self._stop_joint, [finite_argument(acc, "acc")], as_code)

    def set_servo_mode_request(self, mode: int) -> Request[int]:
        return Request(self._set_servo_mode, [int(mode)], as_code)

    def robot_mode_request(self) -> Request[RobotMode]:
        return Request(self._robot_mode, (), as_robot_mode)

    def safety_mode_request(self) -> Request[SafetyMode]:
        return Request(self._safety_mode, (), as_safety_mode)

    def joint_positions_request(self) -> Request[np.ndarray]:
        return Request(self._joint_positions, (), as_vector)

    # --- the same calls one at a time (homing, arming, stopping) --------------------------------------------

    def servo_joint(
        self, q: Any, a: float = 0.0, v: float = 0.0, t: float = 0.008, lookahead_time: float = 0.05, gain: float = 150
    ) -> int:
        return self._single(self.servo_joint_request(q, a, v, t, lookahead_time, gain))

    def stop_joint(self, acc: float) -> int:
        return self._single(self.stop_joint_request(acc))

    def set_servo_mode(self, mode: int) -> int:
        return self._single(self.set_servo_mode_request(mode))

    def robot_mode(self) -> RobotMode:
        return self._single(self.robot_mode_request())

    def safety_mode(self) -> SafetyMode:
        return self._single(self.safety_mode_request())

    def joint_positions(self) -> np.ndarray:
        return self._single(self.joint_positions_request())
