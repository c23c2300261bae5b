"""Where the servo thread's samples go: non-blocking sinks, a ring one consumer drains, a fan-out to all."""

from __future__ import annotations

import contextlib
from collections import deque
from typing import Protocol

from harvestd.servo.messages import ServoSample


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
