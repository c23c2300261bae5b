"""The ARCS JSON-RPC vocabulary both arm clients share: modes, errors, typed results and the wire format.

The asyncio client (`aubo_rpc`) and the blocking servo-thread client (`aubo_sync`) differ only in how they
wait; what a request looks like, what counts as a well-formed reply, how a return code becomes an exception
and how a result is checked before anyone trusts it are decided here, once. Everything in this module is
pure: no sockets, no event loop.
"""

from __future__ import annotations

import enum
import json
import math
import os
import socket
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, TypeVar

import numpy as np

from harvestd.drivers.json_stream import JsonParseError

JOINTS = 6
QUEUE_FULL = 2  # the positive "warning" code that means: not accepted, send again later


class RobotMode(enum.StrEnum):
    """`RobotState.getRobotModeType`, spelled as the controller spells it (including "Maintaince")."""

    NO_CONTROLLER = "NoController"
    DISCONNECTED = "Disconnected"
    CONFIRM_SAFETY = "ConfirmSafety"
    BOOTING = "Booting"
    POWER_OFF = "PowerOff"
    POWER_ON = "PowerOn"
    IDLE = "Idle"
    BRAKE_RELEASING = "BrakeReleasing"
    BACK_DRIVE = "BackDrive"
    RUNNING = "Running"
    MAINTAINCE = "Maintaince"
    ERROR = "Error"
    POWER_OFFING = "PowerOffing"


class SafetyMode(enum.StrEnum):
    """`RobotState.getSafetyModeType`."""

    UNDEFINED = "Undefined"
    NORMAL = "Normal"
    REDUCED_MODE = "ReducedMode"
    RECOVERY = "Recovery"
    VIOLATION = "Violation"
    PROTECTIVE_STOP = "ProtectiveStop"
    SAFEGUARD_STOP = "SafeguardStop"
    SYSTEM_EMERGENCY_STOP = "SystemEmergencyStop"
    ROBOT_EMERGENCY_STOP = "RobotEmergencyStop"
    FAULT = "Fault"

    @property
    def allows_motion(self) -> bool:
        """Servo commands go only while safety is Normal or ReducedMode."""
        return self in (SafetyMode.NORMAL, SafetyMode.REDUCED_MODE)


class ServoMode(enum.IntEnum):
    """`MotionControl.setServoModeSelect` argument."""

    OFF = 0
    PLANNED = 1  # planned servo: each servoJoint replaces the target


# --- errors -------------------------------------------------------------------------------------------------


class AuboError(Exception):
    """Anything that went wrong talking to the arm controller."""


class AuboConnectionError(AuboError, ConnectionError):
    """No connection, or it was lost (calls in flight then are never re-sent)."""


class AuboTimeoutError(AuboError, TimeoutError):
    """A reply did not come in time; the request's id is forgotten and a late reply is dropped."""

    def __init__(self, method: str, timeout: float) -> None:
        super().__init__(f"{method}: no reply within {timeout * 1000:.0f} ms")
        self.method = method
        self.timeout = timeout


class AuboProtocolError(AuboError):
    """The controller sent something that is not a well-formed reply to what was asked."""


class AuboStateError(AuboError):
    """The arm is in a mode that refuses the operation, or a sequence got stuck in one."""


class AuboCallError(AuboError):
    """The controller answered a call with a negative return code (or the queue-full warning)."""

    meaning = "error code"

    def __init__(self, method: str, code: int) -> None:
        super().__init__(f"{method} returned {code} ({self.meaning})")
        self.method = method
        self.code = code


class RobotNotRunningError(AuboCallError):
    meaning = "robot not Running"


class InvalidArgumentError(AuboCallError):
    meaning = "invalid argument"


class NotInServoModeError(AuboCallError):
    meaning = "not in servo mode"


class QueueFullWarning(AuboCallError):
    """Code 2: the controller's queue is full and the command was not taken; sending it again is safe."""

    meaning = "queue full, retry"


class RpcError(AuboError):
    """A JSON-RPC level error object instead of a result."""

    def __init__(self, code: int, message: str, method: str | None = None) -> None:
        where = f"{method}: " if method else ""
        super().__init__(f"{where}JSON-RPC error {code}: {message}")
        self.code = code
        self.message = message
        self.method = method


class ParseError(RpcError):
    """-32700: the controller could not parse what it received."""


class InvalidRequestError(RpcError):
    """-32600."""


class MethodNotFoundError(RpcError):
    """-32601."""


class InvalidParamsError(RpcError):
    """-32602."""


_CALL_ERRORS: dict[int, type[AuboCallError]] = {
    -1: RobotNotRunningError,
    -5: InvalidArgumentError,
    -13: NotInServoModeError,
    QUEUE_FULL: QueueFullWarning,
}
_RPC_ERRORS: dict[int, type[RpcError]] = {
    -32700: ParseError,
    -32600: InvalidRequestError,
    -32601: MethodNotFoundError,
    -32602: InvalidParamsError,
}


def call_error(method: str, code: int) -> AuboCallError:
    return _CALL_ERRORS.get(code, AuboCallError)(method, code)


def rpc_error(code: int, message: str, method: str | None = None) -> RpcError:
    return _RPC_ERRORS.get(code, RpcError)(code, message, method)


# --- typed values at the boundary ---------------------------------------------------------------------------


@dataclass(frozen=True)
class DriverHealth:
    """What the daemon watches to decide whether the controller link is usable."""

    connected: bool
    last_reply_age_s: float | None  # None until the first reply
    reconnects: int
    timeouts: int
    malformed: int
    late_replies: int = 0  # replies that came after their call had timed out (dropped)


@dataclass(frozen=True)
class KinematicsParam:
    """`RobotConfig.getKinematicsParam`: the modified-DH columns in joint order (`docs/formats.md`)."""

    a: tuple[float, ...]  # a(i-1)
    alpha: tuple[float, ...]  # alpha(i-1)
    d: tuple[float, ...]
    theta: tuple[float, ...]  # joint offsets
    beta: tuple[float, ...]


# --- wire format ----------------------------------------------------------------------------------------------


class Reply(NamedTuple):
    """A well-formed JSON-RPC response: exactly one of `result` and `error` is meaningful."""

    id: int | None
    result: Any
    error: RpcError | None


_encode = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode


def encode_request(request_id: int, method: str, params: Sequence[Any]) -> bytes:
    """A compact request; NaN or infinity in `params` is a ValueError, never sent."""
    return _encode({"jsonrpc": "2.0", "method": method, "params": params, "id": request_id}).encode()


def parse_reply(item: Any) -> Reply:
    """Check one decoded stream item against JSON-RPC 2.0; AuboProtocolError when it is not a response."""
    if isinstance(item, JsonParseError):
        raise AuboProtocolError(f"unparseable reply ({item.message}): {item.raw[:80]!r}")
    if type(item) is not dict:
        raise AuboProtocolError(f"reply is not a JSON object: {_describe(item)}")
    if item.get("jsonrpc") != "2.0":
        raise AuboProtocolError(f"reply without jsonrpc 2.0: {_describe(item)}")
    request_id = item.get("id", False)
    if request_id is not None and type(request_id) is not int:
        raise AuboProtocolError(f"reply with an invalid id: {_describe(item)}")
    has_result, error = "result" in item, item.get("error")
    if error is not None:
        if has_result or type(error) is not dict or type(error.get("code")) is not int:
            raise AuboProtocolError(f"malformed error reply: {_describe(item)}")
        message = error.get("message")
        return Reply(request_id, None, rpc_error(error["code"], message if isinstance(message, str) else ""))
    if not has_result or request_id is None:
        raise AuboProtocolError(f"reply without a result: {_describe(item)}")
    return Reply(request_id, item["result"], None)


def result_of(method: str, reply: Reply) -> Any:
    """The reply's result, or the RpcError it carries (named after the call it answers)."""
    if reply.error is not None:
        raise rpc_error(reply.error.code, reply.error.message, method)
    return reply.result


class RecentIds:
    """Ids of calls that gave up waiting, so a reply arriving later is recognised as late, not as hostile.

    Bounded: a peer that never answers cannot make it grow without limit.
    """

    def __init__(self, capacity: int = 4096) -> None:
        self._capacity = capacity
        self._ids: dict[int, None] = {}

    def add(self, request_id: int) -> None:
        self._ids[request_id] = None
        if len(self._ids) > self._capacity:
            del self._ids[next(iter(self._ids))]

    def take(self, request_id: int) -> bool:
        """True (and forget it) when `request_id` was given up on."""
        return self._ids.pop(request_id, False) is None


def for_call(cause: AuboError, method: str) -> AuboError:
    """A fresh exception naming the call it fails (one instance must not be raised in many tasks)."""
    if isinstance(cause, RpcError):
        return rpc_error(cause.code, cause.message, method)
    return type(cause)(f"{method}: {cause}")


def unmatched_reply_error(reply: Reply) -> AuboError:
    """What the waiting calls learn when a reply answers none of them (an id never sent, or a null id)."""
    if reply.id is None and reply.error is not None:
        return reply.error
    return AuboProtocolError(f"reply with an id that no call is waiting for: {reply.id!r}")


# --- arguments ------------------------------------------------------------------------------------------------


def joint_argument(q: Any, name: str = "q") -> list[float]:
    """A joint vector as the list the controller takes; a wrong shape or a non-finite value is a ValueError.

    Plain Python on six floats: this runs 125 times a second in the servo thread, where numpy's per-call
    overhead would cost more than the check.
    """
    if isinstance(q, np.ndarray) and q.shape != (JOINTS,):
        raise ValueError(f"{name}: expected {JOINTS} joint values, got shape {q.shape}")
    if isinstance(q, str | bytes):
        raise ValueError(f"{name}: expected {JOINTS} joint values, got {_describe(q)}")
    try:
        values = [float(x) for x in (q.tolist() if isinstance(q, np.ndarray) else q)]
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected {JOINTS} joint values, got {_describe(q)}") from None
    if len(values) != JOINTS:
        raise ValueError(f"{name}: expected {JOINTS} joint values, got {len(values)}")
    if not all(map(math.isfinite, values)):
        raise ValueError(f"{name}: non-finite joint value in {values}")
    return values


def finite_argument(value: float, name: str) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value}")
    return value


# --- result checks ----------------------------------------------------------------------------------------------
# Each takes the method name (for the message) and the raw result, and returns the typed value or raises
# AuboProtocolError. A negative integer where a value was expected is the controller's error code.


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _refused(method: str, result: Any) -> None:
    if type(result) is int and result < 0:
        raise call_error(method, result)


def as_code(method: str, result: Any) -> int:
    """A command's return code: 0 or a positive warning; errors and queue-full raise."""
    if type(result) is not int:
        raise AuboProtocolError(f"{method}: expected an integer return code, got {_describe(result)}")
    if result < 0 or result == QUEUE_FULL:
        raise call_error(method, result)
    return result


def as_bool(method: str, result: Any) -> bool:
    if type(result) is not bool:
        _refused(method, result)
        raise AuboProtocolError(f"{method}: expected a boolean, got {_describe(result)}")
    return result


def as_int(method: str, result: Any) -> int:
    if type(result) is not int:
        raise AuboProtocolError(f"{method}: expected an integer, got {_describe(result)}")
    _refused(method, result)
    return result


def as_vector(method: str, result: Any, length: int = JOINTS) -> np.ndarray:
    """A list of `length` finite numbers as a float array (large literals such as 1e999 parse to inf)."""
    if type(result) is not list or len(result) != length or not all(type(x) in (float, int) for x in result):
        _refused(method, result)
        raise AuboProtocolError(f"{method}: expected a list of {length} numbers, got {_describe(result)}")
    if not all(map(_finite, result)):
        raise AuboProtocolError(f"{method}: non-finite value in {_describe(result)}")
    return np.array(result, dtype=float)


def _finite(x: float) -> bool:
    """A finite float, or an int a float can hold (ints compare exactly: a 400-digit one must not overflow)."""
    return math.isfinite(x) if type(x) is float else abs(x) <= sys.float_info.max


def as_names(method: str, result: Any) -> tuple[str, ...]:
    if type(result) is not list or not result or not all(isinstance(x, str) and x for x in result):
        raise AuboProtocolError(f"{method}: expected a non-empty list of names, got {_describe(result)}")
    return tuple(result)


_Mode = TypeVar("_Mode", RobotMode, SafetyMode)


def as_enum(cls: type[_Mode]) -> Callable[[str, Any], _Mode]:
    def check(method: str, result: Any) -> _Mode:
        if isinstance(result, str) and result in cls._value2member_map_:
            return cls(result)
        _refused(method, result)
        raise AuboProtocolError(f"{method}: not a {cls.__name__}: {_describe(result)}")

    return check


as_robot_mode = as_enum(RobotMode)
as_safety_mode = as_enum(SafetyMode)


def as_kinematics(method: str, result: Any) -> KinematicsParam:
    if type(result) is not dict:
        _refused(method, result)
        raise AuboProtocolError(f"{method}: expected an object of DH columns, got {_describe(result)}")
    columns = {}
    for key in ("a", "alpha", "d", "theta", "beta"):
        if key not in result:
            raise AuboProtocolError(f"{method}: DH column {key!r} missing")
        columns[key] = tuple(as_vector(f"{method}[{key!r}]", result[key]).tolist())
    return KinematicsParam(**columns)


def os_error_text(exc: OSError) -> str:
    """A short reason for a socket error ("Connection refused"), without asyncio's address decorations."""
    if isinstance(exc, socket.gaierror):
        return exc.strerror or str(exc)
    if isinstance(exc, TimeoutError):
        return "timed out"
    if exc.errno:
        return os.strerror(exc.errno)
    return str(exc) or type(exc).__name__
