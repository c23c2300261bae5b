"""Collision checks of straight joint-space motions, certified from clearances instead of dense sampling.

If every point of the robot moves at most `delta` between two configurations, the clearance (a
minimum of segment-to-curve distances) changes by at most `delta`. A point at distance `r` from
joint `j`'s axis moves at most `r |dq_j|`, so on the straight motion from `q_a` to `q_b` every
point moves at most the *sweep* `sum_j lever_arm[j] |q_b[j] - q_a[j]|`. An interval whose end
clearances `c_a`, `c_b` (above the margin `m`) satisfy `(c_a - m) + (c_b - m) >= sweep` is therefore
free over its whole length: at any point of it, the nearer end is close enough. Intervals that
cannot be certified are cut in four (all of them in one vectorised call per level) until their sweep is
below `step`, where both ends being free is accepted: no robot point then moves more than `step`
(a few millimetres) between checked configurations, so nothing can slip through a 1 cm stem, and
every configuration of a motion that passes keeps more than `margin - step / 2`.

Far from the stems a motion is certified from a handful of configurations; near them the check
becomes the dense one. The lever arms bound the distance from each joint axis to the capsule end
points (DH frame origins 3-6 and the TCP; the held truss hangs rigidly under the TCP).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# (n, 6) configurations -> (n,) signed clearance to the obstacles, m.
ClearanceFunction = Callable[[FloatArray], FloatArray]

_SPLIT = 4  # an interval that cannot be certified is cut into this many, evaluated in one call per level


def lever_arms(a: ArrayLike, d: ArrayLike, tool_length: float) -> FloatArray:
    """Per joint, an upper bound on the distance from its axis to every capsule end point.

    `a`, `d` are the modified-DH columns (`a[i]` = a(i-1), `d[i]` = d(i)). Frame j's origin lies on
    joint j's axis, and each later frame origin is at most |a(i-1)| + |d(i)| from the previous one.
    """
    link = np.abs(np.asarray(a, dtype=float)) + np.abs(np.asarray(d, dtype=float))
    after = np.concatenate([np.cumsum(link[::-1])[::-1][1:], [0.0]])  # sum over links j+1..6
    return after + float(tool_length)


@dataclass(frozen=True)
class SweptCheck:
    """Collision-free configurations (clearance above `margin`) and certified straight motions between them."""

    clearance: ClearanceFunction
    lever_arm: tuple[float, ...]
    margin: float
    step: float  # m of sweep below which an interval is accepted on its free ends
    coarse: float = 0.2  # m of sweep between the configurations evaluated first on a long motion

    def sweep(self, q_a: FloatArray, q_b: FloatArray) -> FloatArray:
        sweep: FloatArray = np.abs(np.asarray(q_b) - np.asarray(q_a)) @ np.asarray(self.lever_arm)
        return sweep

    def is_free(self, q: FloatArray) -> BoolArray:
        """(n,) True where configurations (n, 6) keep more than the margin."""
        return self.clearance(np.asarray(q, dtype=float).reshape(-1, 6)) > self.margin

    def motion_is_free(self, q_a: ArrayLike, q_b: ArrayLike) -> bool:
        """The straight motion from `q_a` to `q_b`, both ends included."""
        a = np.asarray(q_a, dtype=float)
        b = np.asarray(q_b, dtype=float)
        count = max(1, math.ceil(float(self.sweep(a, b)) / self.coarse))
        states = a + np.linspace(0.0, 1.0, count + 1)[:, None] * (b - a)
        c = self.clearance(states)
        if np.any(c <= self.margin):
            return False
        return bool(np.all(self._certify(states[:-1], states[1:], c[:-1], c[1:])))

    def polyline_is_free(self, q: FloatArray) -> BoolArray:
        """(n,) for samples (n, 6): True where the sample and the straight motion from the previous one are free."""
        q = np.asarray(q, dtype=float).reshape(-1, 6)
        c = self.clearance(q)
        free = c > self.margin
        ok = free.copy()
        if len(q) > 1:
            both = free[:-1] & free[1:]
            motion = np.zeros(len(q) - 1, dtype=bool)
            rows = np.flatnonzero(both)
            motion[rows] = self._certify(q[:-1][rows], q[1:][rows], c[:-1][rows], c[1:][rows])
            ok[1:] &= motion
        return ok

    def _certify(self, q_a: FloatArray, q_b: FloatArray, c_a: FloatArray, c_b: FloatArray) -> BoolArray:
        """(m,) for intervals with free ends: True where the whole straight interval is free."""
        return certify(q_a, q_b, c_a, c_b, self.clearance, np.asarray(self.lever_arm), self.margin, self.step)


def certify(
    q_a: FloatArray,
    q_b: FloatArray,
    c_a: FloatArray,
    c_b: FloatArray,
    clearance: ClearanceFunction,
    lever_arm: FloatArray,
    margin: float,
    step: float,
    all_or_none: bool = False,
) -> BoolArray:
    """(m,) for straight intervals q_a-q_b (m, 6) whose ends keep more than `margin` (clearances c_a, c_b):
    True where the whole interval does (the module's bound, cut in `_SPLIT` down to `step` of sweep).
    `all_or_none`: all False as soon as one interval fails (for a motion that is free only as a whole)."""
    ok = np.ones(len(q_a), dtype=bool)
    owner = np.arange(len(q_a))
    fractions = np.arange(1, _SPLIT) / _SPLIT
    while len(owner):
        sweep = np.abs(q_b - q_a) @ lever_arm
        open_ = ((c_a - margin) + (c_b - margin) < sweep) & (sweep > step) & ok[owner]
        if not np.any(open_):
            break
        q_a, q_b, c_a, c_b, owner = q_a[open_], q_b[open_], c_a[open_], c_b[open_], owner[open_]
        inner = q_a[:, None, :] + fractions[None, :, None] * (q_b - q_a)[:, None, :]  # (m, SPLIT - 1, 6)
        c_inner = clearance(inner.reshape(-1, 6)).reshape(len(owner), _SPLIT - 1)
        blocked = np.any(c_inner <= margin, axis=1)
        if all_or_none and blocked.any():
            return np.zeros_like(ok)
        ok[owner[blocked]] = False
        # Each interval becomes SPLIT pieces: ends (q_a, inner..., q_b).
        points = np.concatenate([q_a[:, None], inner, q_b[:, None]], axis=1)
        values = np.concatenate([c_a[:, None], c_inner, c_b[:, None]], axis=1)
        q_a, q_b = points[:, :-1].reshape(-1, 6), points[:, 1:].reshape(-1, 6)
        c_a, c_b = values[:, :-1].reshape(-1), values[:, 1:].reshape(-1)
        owner = np.repeat(owner, _SPLIT)
    return ok
