"""Every accepted servo target with its arrival time: the ground truth a servo-loop test compares with.

A fixed-size ring of rows `[t_arrival, q1..q6]` indexed by a running count, so a reader pages through
it with `read(next)` and a long run costs bounded memory (the oldest rows are overwritten; a reader
that falls behind resumes at the oldest row still held).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


class ServoLog:
    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"servo log capacity must be >= 1, got {capacity}")
        self._rows = np.zeros((capacity, 7))
        self._count = 0

    @property
    def count(self) -> int:
        """Targets accepted since the start (or the last clear), including overwritten ones."""
        return self._count

    def append(self, t_arrival: float, q: NDArray[np.float64]) -> None:
        row = self._rows[self._count % len(self._rows)]
        row[0] = t_arrival
        row[1:] = q
        self._count += 1

    def read(self, start: int, limit: int) -> tuple[int, NDArray[np.float64]]:
        """Up to `limit` rows from index `start` on, and the index after the last one returned."""
        first = max(0, self._count - len(self._rows))
        begin = min(max(start, first), self._count)
        end = min(self._count, begin + max(limit, 0))
        indices = np.arange(begin, end) % len(self._rows)
        return end, self._rows[indices].copy()

    def clear(self) -> None:
        self._count = 0
