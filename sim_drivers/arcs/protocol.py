"""JSON-RPC 2.0 as ARCS speaks it: envelopes, positional parameter checking, dispatch to a method table.

Transport-free: `Dispatcher.handle` takes one decoded message (or the decoder's `JsonParseError`) and
returns what to answer (`None` for a notification, a list for a batch). Error codes follow JSON-RPC:
-32700 unparseable, -32600 not a request object, -32601 unknown method, -32602 wrong parameter count
or types, -32603 a failure inside the method (a bug, logged).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from harvestd.drivers.json_stream import JsonParseError

log = logging.getLogger(__name__)

PARSE_ERROR, INVALID_REQUEST, METHOD_NOT_FOUND, INVALID_PARAMS, INTERNAL_ERROR = -32700, -32600, -32601, -32602, -32603


class Kind(Enum):
    """The JSON type a positional parameter must have, and what the method receives."""

    JOINTS = "a list of 6 numbers"  # -> float ndarray (6,)
    NUMBER = "a number"  # -> float
    INT = "an integer"  # -> int
    BOOL = "a boolean"  # -> bool
    STRING = "a string"  # -> str


@dataclass(frozen=True)
class Method:
    call: Callable[..., Any]
    params: tuple[tuple[str, Kind], ...] = ()


def method(call: Callable[..., Any], **params: Kind) -> Method:
    """A method taking the named positional parameters, in the order given."""
    return Method(call, tuple(params.items()))


@dataclass(frozen=True)
class Response:
    id: Any
    result: Any = None
    error: tuple[int, str] | None = None

    def to_json(self) -> dict[str, Any]:
        if self.error is not None:
            return {"jsonrpc": "2.0", "id": self.id, "error": {"code": self.error[0], "message": self.error[1]}}
        return {"jsonrpc": "2.0", "id": self.id, "result": self.result}


class _InvalidParams(Exception):
    pass


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _convert(value: Any, kind: Kind) -> Any:
    if kind is Kind.JOINTS:
        if isinstance(value, list) and len(value) == 6 and all(_is_number(v) for v in value):
            return np.asarray(value, dtype=float)
    elif kind is Kind.NUMBER:
        if _is_number(value):
            return float(value)
    elif kind is Kind.INT:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif kind is Kind.BOOL:
        if isinstance(value, bool):
            return value
    elif isinstance(value, str):
        return value
    raise _InvalidParams(kind.value)


def _valid_id(value: Any) -> bool:
    return value is None or isinstance(value, str) or _is_number(value)


class Dispatcher:
    def __init__(self, methods: Mapping[str, Method]) -> None:
        self._methods = methods

    def handle(self, message: Any) -> Response | list[Response] | None:
        if isinstance(message, JsonParseError):
            return Response(None, error=(PARSE_ERROR, f"Parse error: {message.message}"))
        if isinstance(message, list):
            if not message:
                return Response(None, error=(INVALID_REQUEST, "Invalid Request: empty batch"))
            replies = [r for r in (self._handle_one(m) for m in message) if r is not None]
            return replies or None
        return self._handle_one(message)

    def _handle_one(self, request: Any) -> Response | None:
        if not isinstance(request, dict):
            return Response(None, error=(INVALID_REQUEST, "Invalid Request: expected a JSON object"))
        request_id = request.get("id")
        if not _valid_id(request_id):
            return Response(None, error=(INVALID_REQUEST, "Invalid Request: id must be a string, number or null"))
        name, params = request.get("method"), request.get("params", [])
        if request.get("jsonrpc") != "2.0" or not isinstance(name, str):
            return Response(request_id, error=(INVALID_REQUEST, 'Invalid Request: needs "jsonrpc": "2.0" and a method'))
        response = self._call(name, params, request_id)
        return response if "id" in request else None

    def _call(self, name: str, params: Any, request_id: Any) -> Response:
        entry = self._methods.get(name)
        if entry is None:
            return Response(request_id, error=(METHOD_NOT_FOUND, f"Method not found: {name}"))
        if not isinstance(params, list):
            return Response(request_id, error=(INVALID_PARAMS, f"{name}: params must be a positional array"))
        if len(params) != len(entry.params):
            names = ", ".join(p for p, _ in entry.params)
            return Response(
                request_id,
                error=(INVALID_PARAMS, f"{name} takes {len(entry.params)} params ({names}), got {len(params)}"),
            )
        args = []
        for index, (value, (param, kind)) in enumerate(zip(params, entry.params, strict=True)):
            try:
                args.append(_convert(value, kind))
            except _InvalidParams:
                return Response(
                    request_id, error=(INVALID_PARAMS, f"{name}: param {index} ({param}) must be {kind.value}")
                )
        try:
            return Response(request_id, result=entry.call(*args))
        except Exception as exc:  # a fault inside the simulator must not take the connection down
            log.exception("sim ARCS: %s failed", name)
            return Response(request_id, error=(INTERNAL_ERROR, f"Internal error in {name}: {exc}"))
