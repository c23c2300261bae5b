"""Jerk-limited joint streaming with ruckig: the last stage before a joint target leaves harvestd.

Both the offline rollout of `harvestd plan` and the servo loop pass every tick through a
`JointLimiter`, so a planned trajectory and the stream the arm receives obey the same speed,
acceleration, jerk and position limits. The limiter keeps its own (ideal) joint state; each step
asks ruckig for the state one period later that moves toward the tick's wish as fast as the limits
allow:
- `step_velocity(qd)`: the controller's joint velocity command (ruckig's velocity interface);
- `step_track(q, qd)`: a sample of a precomputed stream, reached exactly one period later when the
  limits permit, so a stream already within limits passes through unchanged;
- `step_stop()`: brake to rest at the acceleration and jerk limits.
Position limits: a step is taken only if ruckig can still brake to rest from the state it leads to
without leaving the joint range (checked on the brake trajectory's position extrema); otherwise the
limiter brakes now. Since braking from a state that can brake stays within range, no command ever
leaves it, whatever the wish.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from ruckig import (
    ControlInterface,
    InputParameter,
    OutputParameter,
    Result,
    Ruckig,
    RuckigError,
    Synchronization,
    Trajectory,
)

if TYPE_CHECKING:
    from harvestd.config import ArmConfig, Config

FloatArray = NDArray[np.float64]

# A joint moving less than this (rad) counts as still; its limits keep a floor so ruckig accepts them.
_STILL = 1e-9


@dataclass(frozen=True)
class JointLimits:
    """Kinematic limits of the six joints (rad, rad/s, rad/s^2, rad/s^3)."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    max_velocity: tuple[float, ...]
    max_acceleration: tuple[float, ...]
    max_jerk: tuple[float, ...]

    @classmethod
    def from_arm_config(cls, arm: ArmConfig) -> JointLimits:
        """From `harvestd.config.ArmConfig` (degrees there, radians here)."""
        return cls(
            lower=tuple(np.radians(arm.joint_lower_limit_deg)),
            upper=tuple(np.radians(arm.joint_upper_limit_deg)),
            max_velocity=tuple(arm.joint_max_speed),
            max_acceleration=tuple(arm.joint_max_acceleration),
            max_jerk=tuple(arm.joint_max_jerk),
        )

    @classmethod
    def for_plans(cls, config: Config) -> JointLimits:
        """The limits a planned trajectory keeps: the arm's, scaled by `planner.limit_shares`.

        The servo loop's limiter holds the arm's full limits; a stream planned right at them is often in a
        state the limiter cannot reach in one period (the velocity and acceleration it is sent with come from
        a spline through the samples), so it would have to be slowed as a whole. A plan a little inside the
        limits is sent as planned.
        """
        speed, acceleration, jerk = config.planner.limit_shares
        return cls.from_arm_config(config.arm).scaled(speed, acceleration, jerk)

    def scaled(self, speed: float, acceleration: float, jerk: float) -> JointLimits:
        """The same position range with each of the speed, acceleration and jerk limits scaled."""
        return dataclasses.replace(
            self,
            max_velocity=tuple(speed * v for v in self.max_velocity),
            max_acceleration=tuple(acceleration * a for a in self.max_acceleration),
            max_jerk=tuple(jerk * j for j in self.max_jerk),
        )

    def contains(self, q: FloatArray, margin: float = 0.0) -> bool:
        return bool(np.all(q >= np.asarray(self.lower) + margin) and np.all(q <= np.asarray(self.upper) - margin))


class LimiterError(RuntimeError):
    """ruckig refused the input (a bug upstream, e.g. a non-finite command)."""


class JointLimiter:
    """One ruckig instance at the servo period, holding the streamed joint state."""

    def __init__(self, limits: JointLimits, dt: float, q0: FloatArray) -> None:
        self.limits = limits
        self.dt = dt
        self._lower = np.asarray(limits.lower, dtype=float)
        self._upper = np.asarray(limits.upper, dtype=float)
        self._vmax = np.asarray(limits.max_velocity, dtype=float)
        self._amax = np.asarray(limits.max_acceleration, dtype=float)
        self._jmax = np.asarray(limits.max_jerk, dtype=float)
        self._otg = Ruckig(6, dt)
        self._inp = InputParameter(6)
        self._out = OutputParameter(6)
        self._set_limits(self._vmax, self._amax, self._jmax)
        self._brake = InputParameter(6)
        self._brake.control_interface = ControlInterface.Velocity
        self._brake.max_velocity = list(limits.max_velocity)
        self._brake.max_acceleration = list(limits.max_acceleration)
        self._brake.max_jerk = list(limits.max_jerk)
        self._brake.target_velocity = [0.0] * 6
        self._brake.target_acceleration = [0.0] * 6
        self._brake_otg = Ruckig(6)
        self._brake_trajectory = Trajectory(6)
        self._toward: tuple[FloatArray, tuple[FloatArray, FloatArray, FloatArray]] | None = None
        self.reset(q0)

    @property
    def q(self) -> FloatArray:
        return np.array(self._inp.current_position)

    @property
    def qd(self) -> FloatArray:
        return np.array(self._inp.current_velocity)

    @property
    def qdd(self) -> FloatArray:
        return np.array(self._inp.current_acceleration)

    @property
    def at_rest(self) -> bool:
        return bool(np.all(np.abs(self.qd) < 1e-6) and np.all(np.abs(self.qdd) < 1e-6))

    def reset(self, q: FloatArray, qd: FloatArray | None = None, qdd: FloatArray | None = None) -> None:
        """Start again from a measured state (after a stop, or when the arm was moved by other means)."""
        self._inp.current_position = [float(x) for x in q]
        self._inp.current_velocity = [0.0] * 6 if qd is None else [float(x) for x in qd]
        self._inp.current_acceleration = [0.0] * 6 if qdd is None else [float(x) for x in qdd]
        self._otg.reset()
        self._toward = None

    def step_velocity(self, qd_wish: FloatArray) -> FloatArray:
        """The next joint position when the controller asks for joint velocity `qd_wish`."""
        qd_wish = _finite(qd_wish, "velocity command")
        self._toward = None
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.synchronization = Synchronization.Time
        self._inp.target_velocity = [float(x) for x in np.clip(qd_wish, -self._vmax, self._vmax)]
        self._inp.target_acceleration = [0.0] * 6
        self._inp.minimum_duration = None
        return self._update()

    def step_toward(self, q_goal: FloatArray) -> FloatArray:
        """The next joint position of the move to rest at `q_goal`, every joint arriving together and, from
        rest, along the straight line in joint space.

        ruckig's phase synchronisation keeps to the line only when every joint's profile can be a scaled copy
        of the slowest one's; when the joints' limit ratios differ it falls back to time synchronisation,
        which leaves the line (the free-space segment OPS checked). Limits proportional to each joint's
        share of the move make the scaled copy always possible: the move is as fast as the limiting joint
        allows, and straight.
        """
        goal = np.clip(_finite(q_goal, "goal"), self._lower, self._upper)
        self._inp.control_interface = ControlInterface.Position
        self._inp.synchronization = Synchronization.Phase
        self._inp.target_position = [float(x) for x in goal]
        self._inp.target_velocity = [0.0] * 6
        self._inp.target_acceleration = [0.0] * 6
        self._inp.minimum_duration = None
        if self._toward is None or not np.array_equal(self._toward[0], goal):
            # The proportional limits are fixed when a move starts from rest and kept until it ends; a move
            # begun in motion (a stop, a new goal) keeps the full limits, as no line holds there.
            self._toward = (goal, self._along(goal - self.q) if self.at_rest else (self._vmax, self._amax, self._jmax))
        self._set_limits(*self._toward[1])
        try:
            return self._update()
        finally:
            self._set_limits(self._vmax, self._amax, self._jmax)

    def _along(self, delta: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Speed, acceleration and jerk limits proportional to |delta|, each as high as every joint allows."""
        share = np.abs(delta)
        moving = share > _STILL
        if not np.any(moving):
            return self._vmax, self._amax, self._jmax
        scaled = []
        for limit in (self._vmax, self._amax, self._jmax):
            rate = float(np.min(limit[moving] / share[moving]))
            scaled.append(np.maximum(share * rate, _STILL * limit))
        return scaled[0], scaled[1], scaled[2]

    def _set_limits(self, velocity: FloatArray, acceleration: FloatArray, jerk: FloatArray) -> None:
        self._inp.max_velocity = [float(x) for x in velocity]
        self._inp.max_acceleration = [float(x) for x in acceleration]
        self._inp.max_jerk = [float(x) for x in jerk]

    def step_track(
        self, q_target: FloatArray, qd_target: FloatArray | None = None, qdd_target: FloatArray | None = None
    ) -> FloatArray:
        """The next joint position toward a stream sample, arriving one period later if the limits allow."""
        q_target = np.clip(_finite(q_target, "position target"), self._lower, self._upper)
        self._toward = None
        qd_target = np.zeros(6) if qd_target is None else _finite(qd_target, "velocity target")
        qdd_target = np.zeros(6) if qdd_target is None else _finite(qdd_target, "acceleration target")
        self._inp.control_interface = ControlInterface.Position
        self._inp.synchronization = Synchronization.Time
        self._inp.target_position = [float(x) for x in q_target]
        qd_target = np.clip(qd_target, -self._vmax, self._vmax)
        self._inp.target_velocity = [float(x) for x in qd_target]
        self._inp.target_acceleration = [float(x) for x in self._admissible_acceleration(qd_target, qdd_target)]
        self._inp.minimum_duration = self.dt
        return self._update()

    def _admissible_acceleration(self, qd: FloatArray, qdd: FloatArray) -> FloatArray:
        """Cap a target acceleration so that the state can be arrived at without leaving the speed limit.

        Building up acceleration qdd at the jerk limit passes through velocity qd - qdd |qdd| / 2j just
        before the target; ruckig refuses (raises) a target whose approach must exceed vmax, which a
        stream sampled at full speed can ask for.
        """
        qdd = np.clip(qdd, -self._amax, self._amax)
        room_up = np.maximum(self._vmax - qd, 0.0) * 0.999
        room_down = np.maximum(self._vmax + qd, 0.0) * 0.999
        return np.clip(qdd, -np.sqrt(2.0 * self._jmax * room_up), np.sqrt(2.0 * self._jmax * room_down))

    def step_stop(self) -> FloatArray:
        """The next joint position while braking to rest."""
        return self.step_velocity(np.zeros(6))

    def _update(self) -> FloatArray:
        """One ruckig step toward the wish; a wish it cannot reach safely becomes a brake step."""
        if not self._try_update() or not self._can_brake_within_range(
            self._out.new_position, self._out.new_velocity, self._out.new_acceleration
        ):
            self._set_limits(self._vmax, self._amax, self._jmax)
            self._inp.control_interface = ControlInterface.Velocity
            self._inp.target_velocity = [0.0] * 6
            self._inp.target_acceleration = [0.0] * 6
            self._inp.minimum_duration = None
            if not self._try_update():
                raise LimiterError("ruckig cannot even brake from the current state")
        self._out.pass_to_input(self._inp)
        return np.array(self._out.new_position)

    def _try_update(self) -> bool:
        try:
            return self._otg.update(self._inp, self._out) in (Result.Working, Result.Finished)
        except (RuckigError, ValueError):  # ValueError: a result code the binding has no name for (-101)
            return False

    def _can_brake_within_range(self, q: list[float], qd: list[float], qdd: list[float]) -> bool:
        self._brake.current_position = q
        self._brake.current_velocity = qd
        self._brake.current_acceleration = qdd
        try:
            if self._brake_otg.calculate(self._brake, self._brake_trajectory) not in (Result.Working, Result.Finished):
                return False
        except RuckigError:
            return False
        extrema = self._brake_trajectory.position_extrema
        return all(lo <= b.min and b.max <= hi for b, lo, hi in zip(extrema, self._lower, self._upper, strict=True))


def _finite(values: FloatArray, what: str) -> FloatArray:
    array = np.asarray(values, dtype=float)
    if array.shape != (6,) or not np.all(np.isfinite(array)):
        raise LimiterError(f"{what} must be 6 finite numbers, got {array.tolist()}")
    return array
