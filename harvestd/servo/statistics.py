"""The servo loop's timing over a rolling window: tick period, lateness and reply time, and its counters."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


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
