"""Hostile replies on demand (`Sim.setReplyDelay`, `Sim.setDropFraction`, `Sim.setReplyCorruption`).

Replies are encoded here, so every reply passes through the same faults: a delay before sending, a
seeded chance of never sending it (the request has already taken effect), and corruption of the next
`count` responses. A batch reply is one message for the delay and the drop, and each response in it
counts once for corruption.
"""

from __future__ import annotations

import json
import random
from typing import Any

from sim_drivers.arcs.protocol import Response

CORRUPTIONS = ("wrong_id", "wrong_type", "huge", "nan", "garbage")
HUGE_BYTES = 4 << 20  # "several MB": past any sane client's message bound
GARBAGE = b"\x00\xfe\x07 ARCS garbage: not JSON \xff\n"


class ReplyFaults:
    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self.delay_s = 0.0
        self.drop_fraction = 0.0
        self._rng = random.Random(0)
        self.corruption: str | None = None
        self.corrupt_remaining = 0

    def set_delay(self, seconds: float) -> None:
        self.delay_s = seconds

    def set_drop(self, fraction: float, seed: int) -> None:
        self.drop_fraction = fraction
        self._rng = random.Random(seed)

    def set_corruption(self, kind: str, count: int) -> None:
        self.corruption = kind if count > 0 else None
        self.corrupt_remaining = count

    def should_drop(self) -> bool:
        return self.drop_fraction > 0.0 and self._rng.random() < self.drop_fraction

    def encode(self, reply: Response | list[Response]) -> bytes:
        if isinstance(reply, list):
            return b"[" + b",".join(self._encode_one(r) for r in reply) + b"]"
        return self._encode_one(reply)

    def _encode_one(self, response: Response) -> bytes:
        kind = self.corruption
        if kind is None:
            return _dumps(response.to_json())
        self.corrupt_remaining -= 1
        if self.corrupt_remaining <= 0:
            self.corruption = None
        if kind == "garbage":
            return GARBAGE
        message = response.to_json()
        if kind == "wrong_id":
            message["id"] = _other_id(response.id)
        elif kind == "wrong_type":
            message.pop("error", None)
            message["result"] = _other_type(response.result)
        elif kind == "huge":
            message.pop("error", None)
            message["result"] = "x" * HUGE_BYTES
        else:
            message.pop("error", None)
            message["result"] = _with_nan(response.result)
        return _dumps(message, allow_nan=kind == "nan")


def _dumps(message: dict[str, Any], allow_nan: bool = False) -> bytes:
    return json.dumps(message, separators=(",", ":"), allow_nan=allow_nan).encode()


def _other_id(request_id: Any) -> Any:
    if isinstance(request_id, int | float):
        return request_id + 1_000_003
    if isinstance(request_id, str):
        return request_id + "-wrong"
    return 1_000_003


def _other_type(result: Any) -> Any:
    return "unexpected" if isinstance(result, list | dict) else {"unexpected": [result]}


def _with_nan(result: Any) -> Any:
    if isinstance(result, list) and result:
        return [float("nan"), *result[1:]]
    return float("nan")
