"""Straight joint-space motions on the true stems, free or not, certified from clearances.

On the straight motion from `q_a` to `q_b` no point of the capsules' axes moves more than
`sweep = sum_j lever_j |q_b[j] - q_a[j]|`, and a clearance changes by at most what its points move.
So a motion whose ends keep `c_a`, `c_b` above the margin `m` with `(c_a - m) + (c_b - m) >= sweep`
is free all along; one that is not is cut in four and its pieces judged alike, down to pieces whose
sweep is below `resolution`, which pass on free ends (every configuration then keeps at least
`m - resolution / 2`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.benchmarking.truth.world import TruthWorld

FloatArray = NDArray[np.float64]

_PIECES = 4


@dataclass(frozen=True)
class MotionCheck:
    world: TruthWorld
    holding: bool
    margin: float
    resolution: float = 0.002  # m

    @property
    def levers(self) -> FloatArray:
        return self.world.arm.lever_arms(self.world.tool.truss_bottom if self.holding else 0.0)

    def state_free(self, q: ArrayLike) -> bool:
        return bool(self.world.clearance(q, self.holding)[0] >= self.margin)

    def clearance(self, q: ArrayLike) -> FloatArray:
        return self.world.clearance(q, self.holding)

    def motion_free(self, q_a: ArrayLike, q_b: ArrayLike) -> bool:
        a, b = np.asarray(q_a, dtype=float), np.asarray(q_b, dtype=float)
        levers = self.levers
        count = max(1, math.ceil(float(np.abs(b - a) @ levers) / 0.1))
        points = a + np.linspace(0.0, 1.0, count + 1)[:, None] * (b - a)
        c = self.clearance(points)
        if np.any(c < self.margin):
            return False
        starts, ends, c_start, c_end = points[:-1], points[1:], c[:-1], c[1:]
        fractions = np.arange(1, _PIECES) / _PIECES
        while len(starts):
            sweep = np.abs(ends - starts) @ levers
            open_ = ((c_start - self.margin) + (c_end - self.margin) < sweep) & (sweep > self.resolution)
            starts, ends, c_start, c_end = starts[open_], ends[open_], c_start[open_], c_end[open_]
            if not len(starts):
                return True
            inner = starts[:, None] + fractions[None, :, None] * (ends - starts)[:, None]
            c_inner = self.clearance(inner.reshape(-1, 6)).reshape(len(starts), _PIECES - 1)
            if np.any(c_inner < self.margin):
                return False
            nodes = np.concatenate((starts[:, None], inner, ends[:, None]), axis=1)
            values = np.concatenate((c_start[:, None], c_inner, c_end[:, None]), axis=1)
            starts, ends = nodes[:, :-1].reshape(-1, 6), nodes[:, 1:].reshape(-1, 6)
            c_start, c_end = values[:, :-1].reshape(-1), values[:, 1:].reshape(-1)
        return True

    def path_free(self, path: ArrayLike) -> bool:
        qs = np.asarray(path, dtype=float).reshape(-1, 6)
        if len(qs) == 1:
            return self.state_free(qs)
        return all(self.motion_free(x, y) for x, y in itertools.pairwise(qs))
