"""Joint-space motion of the simulated arm: one integration step per controller cycle.

Three ways the joints move, each a pure function of the state, so the controller model only chooses
which one applies:
- `TrapezoidMove`: moveJoint's synchronized trapezoidal profile. All joints follow one straight line
  in joint space, scaled by a single path parameter, so they start and stop together; the joint
  closest to its speed or acceleration limit sets the pace.
- `track_step`: planned servo. The joints chase the latest servo target with the target's own
  velocity as feed-forward plus a correction that closes the gap within one send period, capped by a
  braking curve so a joint can always stop at the target within its acceleration limit.
- `brake_step`: every joint decelerates to rest at a given rate (stops, protective stops).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TrapezoidMove:
    """`q(t) = start + delta * s(t)` with `s` a trapezoid (or triangle) from 0 to 1."""

    start: FloatArray
    delta: FloatArray
    path_speed: float  # peak ds/dt
    path_acceleration: float  # |d2s/dt2| while speeding up and slowing down
    duration: float

    @classmethod
    def plan(
        cls,
        start: FloatArray,
        goal: FloatArray,
        max_speed: FloatArray,
        max_acceleration: FloatArray,
        min_duration: float,
    ) -> TrapezoidMove:
        """The fastest synchronized profile within the per-joint limits, stretched to `min_duration`."""
        delta = goal - start
        distance = np.abs(delta)
        moving = distance > 1e-12
        if not np.any(moving):
            return cls(start.copy(), np.zeros(6), 0.0, 0.0, max(min_duration, 0.0))
        speed = float(np.min(max_speed[moving] / distance[moving]))
        accel = float(np.min(max_acceleration[moving] / distance[moving]))
        speed = min(speed, math.sqrt(accel))  # triangle when the cruise speed is never reached
        duration = 1.0 / speed + speed / accel
        if min_duration > duration:
            # Solve 1/V + V/A = T for the lower cruise speed V that takes exactly T.
            speed = (accel * min_duration - math.sqrt(accel**2 * min_duration**2 - 4.0 * accel)) / 2.0
            duration = min_duration
        return cls(start.copy(), delta, speed, accel, duration)

    def sample(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Joint positions and speeds `t` seconds after the start (clamped to the profile's end)."""
        s, ds = self._path(min(max(t, 0.0), self.duration))
        return self.start + self.delta * s, self.delta * ds

    def _path(self, t: float) -> tuple[float, float]:
        if self.path_speed == 0.0:
            return 0.0, 0.0
        v, a, total = self.path_speed, self.path_acceleration, self.duration
        ramp = v / a
        if t < ramp:
            return 0.5 * a * t * t, a * t
        if t <= total - ramp:
            return 0.5 * a * ramp * ramp + v * (t - ramp), v
        left = total - t
        return 1.0 - 0.5 * a * left * left, a * left


def track_step(
    q: FloatArray,
    qd: FloatArray,
    target: FloatArray,
    target_velocity: FloatArray,
    period: float,
    max_speed: FloatArray,
    max_acceleration: FloatArray,
    dt: float,
) -> tuple[FloatArray, FloatArray]:
    """One cycle of planned-servo tracking toward `target`, sent every `period` seconds."""
    error = target - q
    gap = np.abs(error)
    # The fastest speed from which whole cycles of full deceleration still stop within the gap:
    # v^2 / 2a + v dt / 2 = gap.
    braking = max_acceleration * (np.sqrt(0.25 * dt * dt + 2.0 * gap / max_acceleration) - 0.5 * dt)
    correction = np.minimum(gap / max(period, dt), braking)
    wish = np.clip(target_velocity + np.sign(error) * correction, -max_speed, max_speed)
    step = max_acceleration * dt
    qd_next = qd + np.clip(wish - qd, -step, step)
    return q + qd_next * dt, qd_next


def brake_step(q: FloatArray, qd: FloatArray, deceleration: float, dt: float) -> tuple[FloatArray, FloatArray]:
    """One cycle of braking every joint toward rest at `deceleration` rad/s^2."""
    qd_next = qd - np.sign(qd) * np.minimum(np.abs(qd), deceleration * dt)
    return q + 0.5 * (qd + qd_next) * dt, qd_next
