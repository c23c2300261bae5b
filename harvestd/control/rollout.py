"""The OPS trajectory: the task-priority controller run closed-loop at the servo rate on an ideal arm.

Inside the plant, each 8 ms tick the controller (`task_priority.control_tick`) computes a joint
velocity toward the current Cartesian waypoint; `JointLimiter.step_velocity` turns it into the next
joint position within the speed, acceleration, jerk and position limits (the servo loop uses the same
class), and the ideal arm is where the limiter says. The free-space transfers between waypoints given
in joints are `JointLimiter.step_toward`: ruckig's time-optimal move along the straight joint-space
segment OPS checked free. Phases, as the plan file labels them:

- approach: q_init -> transfer vias -> entry (in joint space, from rest to rest at each, to the
  configuration the planner chose) -> pick (Cartesian, converged within `pick_position_tolerance`,
  the angle tolerance, and settled: the cutter closes where this ends);
- cut: braking to rest and holding for `tool.cut_dwell_s` at the pick pose;
- retract: holding the truss, -> lift (if any, an exact corner) -> exit, Cartesian;
- place: -> transfer vias -> the place pose (in joint space), at rest.

Cartesian moves follow a reference moving along the straight line from where the TCP is to the
waypoint, on a jerk-limited profile (ruckig, one degree of freedom) whose speed, acceleration and jerk
ask no joint for more than `line_limit_share` of its limits: chasing a fixed target instead lets the
joints lag their commands and the TCP leave the line the planner checked by centimetres.

A waypoint not reached within `controller.segment_timeout_s`, or a tick where the arm or the held
truss touches a modelled stem (where the controller's collision halt stops the arm; checked for each
segment's samples at once, which is the same and faster), ends the rollout unsuccessfully; the samples
up to there are kept for diagnosis.

A successful rollout's path is then re-timed (`retiming.retime`, with `controller.retime`) at the
planning limits (`JointLimits.for_plans`: a little inside the arm's, so that the servo loop's limiter,
at the arm's, sends the stream unchanged): the controller walks it far below them. The re-timed path
rests at the pick and the place pose; at the lift only when that comes out faster than blending past
it where the blend keeps clear. When no re-timed path keeps clear of the stems, the controller's own
timing is kept.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from ruckig import InputParameter, Result, Ruckig
from ruckig import Trajectory as Trajectory1D

from harvestd.config import Config, ControllerConfig
from harvestd.control.collision import RobotCapsules, StemObstacles, clearance
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimiter, JointLimits
from harvestd.control.ops_types import Phase, Waypoint
from harvestd.control.retiming import RowFront, retime
from harvestd.control.task_priority import (
    ControllerParams,
    ControlOutput,
    ControlTarget,
    StatusCode,
    control_tick,
    joint_rates,
)
from harvestd.control.time_parameterization import TrajectoryError
from harvestd.vision.point_cloud import CropBox

FloatArray = NDArray[np.float64]
_ARRIVED = 1e-6  # rad: a joint-space move has ended (from speed, ruckig may stop a few nanoradians short)
_TOUCH_EXACT = 0.001  # m: the collision halt's test needs clearances exact only this near zero


@dataclass(frozen=True)
class Trajectory:
    """The joint stream of one pick: a sample every `dt`, each labelled with its phase."""

    dt: float
    q: FloatArray  # (N, 6)
    phase: tuple[str, ...]  # (N,)

    @property
    def duration(self) -> float:
        """Sample 0 is the start configuration: (N - 1) dt."""
        return (len(self.q) - 1) * self.dt

    def holding_truss(self) -> NDArray[np.bool_]:
        """Per sample: the truss hangs under the TCP (from the first retract sample on)."""
        return np.isin(np.array(self.phase), (Phase.RETRACT.value, Phase.PLACE.value))


@dataclass(frozen=True)
class RolloutResult:
    ok: bool
    reason: str | None
    trajectory: Trajectory
    statuses: dict[str, int]  # status name -> ticks
    segments: tuple[tuple[str, float], ...]  # (waypoint, seconds spent reaching it), in order
    pick_position_error: float  # m, at the end of the approach
    pick_tilt_error: float  # rad: the approach axis from horizontal at the end of the approach
    compute_time_s: float


def rollout(
    waypoints: Sequence[Waypoint],
    q_init: ArrayLike,
    stems: StemObstacles,
    kinematics: ArmKinematics,
    config: Config,
) -> RolloutResult:
    """Run the controller through the waypoints from `q_init`."""
    start = time.perf_counter()
    c = config.controller
    params = ControllerParams.from_config(config)
    pick_params = dataclasses.replace(params, position_tolerance=c.pick_position_tolerance)
    capsules = RobotCapsules.from_tool_config(config.tool)
    dt = 1.0 / config.servo.rate_hz
    limiter = JointLimiter(JointLimits.from_arm_config(config.arm), dt, np.asarray(q_init, dtype=float))
    q = limiter.q
    samples: list[FloatArray] = [q]
    phases: list[str] = [Phase.APPROACH.value]
    joint_space: list[bool] = [True]  # per sample: on a move toward a waypoint given in joints
    statuses: Counter[str] = Counter()
    segments: list[tuple[str, float]] = []
    pick_error, pick_tilt = math.inf, math.inf
    timeout = math.ceil(c.segment_timeout_s / dt)
    stops: list[int] = []
    lift: int | None = None  # the sample where the controller stopped at the lift waypoint

    def finish(ok: bool, reason: str | None) -> RolloutResult:
        trajectory = Trajectory(dt, np.array(samples), tuple(phases))
        return RolloutResult(
            ok, reason, trajectory, dict(statuses), tuple(segments), pick_error, pick_tilt, time.perf_counter() - start
        )

    for waypoint in waypoints:
        first = len(samples)
        if waypoint.joints is not None:
            # In joint space (the free-space transfers): ruckig's time-optimal move along the straight line
            # OPS checked free, from rest to rest at each via: passing a via in motion cuts its corner, off
            # the lines OPS certified, into stems. The re-timing blends the corners again where that keeps clear.
            goal = np.asarray(waypoint.joints, dtype=float)
            for tick in range(timeout + 1):
                error = float(np.max(np.abs(goal - q)))
                if error <= _ARRIVED and limiter.at_rest:
                    break
                if tick == timeout:
                    return finish(
                        False,
                        f"{waypoint.name} not reached in {c.segment_timeout_s:g} s "
                        f"({math.degrees(error):.1f} deg away)",
                    )
                q = limiter.step_toward(goal)
                samples.append(q)
                phases.append(waypoint.phase.value)
                joint_space.append(True)
        else:
            profile = _LineProfile.start_at(kinematics, limiter, waypoint, c)
            for tick in range(timeout + 1):
                target = _target(waypoint, profile, tick * dt)
                # The collision halt is checked for the segment's samples at once below (the same ticks).
                out = control_tick(q, target, stems, kinematics, pick_params if waypoint.name == "pick" else params)
                statuses[out.status.name] += 1
                done = tick * dt >= profile.duration
                settled = out.status == StatusCode.CONVERGED and _speed(limiter) <= c.settle_speed
                if done and (settled if waypoint.stop else _passed(out, c)):
                    break
                if tick == timeout:
                    return finish(
                        False,
                        f"{waypoint.name} not reached in {c.segment_timeout_s:g} s "
                        f"({out.position_error * 1000:.1f} mm, {math.degrees(max(out.tilt_error, out.yaw_error)):.1f} "
                        f"deg away; {out.status.message})",
                    )
                q = limiter.step_velocity(out.qd)
                samples.append(q)
                phases.append(waypoint.phase.value)
                joint_space.append(False)
        touching = _first_touching(np.array(samples[first:]), waypoint.holding_truss, stems, kinematics, capsules)
        if touching is not None:
            del samples[first + touching :], phases[first + touching :]
            statuses[StatusCode.COLLISION_RISK.name] += 1
            return finish(False, f"{waypoint.name}: {StatusCode.COLLISION_RISK.message}")
        segments.append((waypoint.name, tick * dt))
        if waypoint.name == "pick":
            T = kinematics.fk(q)
            pick_error = float(np.linalg.norm(T[:3, 3] - np.asarray(waypoint.position)))
            pick_tilt = abs(math.asin(max(-1.0, min(1.0, float(T[2, 2])))))
            for _ in range(max(1, round(config.tool.cut_dwell_s / dt))):
                q = limiter.step_stop()
                samples.append(q)
                phases.append(Phase.CUT.value)
                joint_space.append(False)
        if waypoint.phase == Phase.PLACE and waypoint.stop:
            while not limiter.at_rest:
                q = limiter.step_stop()
                samples.append(q)
                phases.append(Phase.PLACE.value)
                joint_space.append(waypoint.joints is not None)
        if waypoint.stop:
            stops.append(len(samples) - 1)
            if waypoint.name == "lift":
                lift = len(samples) - 1
    if c.retime:
        retimed = functools.partial(
            retime,
            np.array(samples),
            phases,
            joint_space,
            limits=JointLimits.for_plans(config),
            dt=dt,
            cut_dwell_s=config.tool.cut_dwell_s,
            path_tolerance=c.retime_path_tolerance,
            blend_radius=c.retime_blend_radius,
            joint_blend_radius=c.retime_joint_blend_radius,
            keep_clearance=c.retime_clearance,
            stems=stems,
            row_front=_row_front(waypoints, config),
            kinematics=kinematics,
            capsules=capsules,
            final_approach=c.retime_final_approach,
        )
        # The lift is an exact corner of the controller's walk (straight up, then out at that height, as W_C
        # checked); re-timed, it is blended where that keeps clear, unless stopping there is faster.
        timings = []
        for stop_set in (stops,) if lift is None else ([s for s in stops if s != lift], stops):
            with contextlib.suppress(TrajectoryError):
                timings.append(retimed(stops=stop_set))
        if timings:  # else the controller's own timing, checked above
            timed = min(timings, key=lambda t: t.duration_s)
            samples, phases = list(timed.q), list(timed.phase)
    return finish(True, None)


def _row_front(waypoints: Sequence[Waypoint], config: Config) -> RowFront | None:
    """The row's front and the camera's crop box around the pick point, as OPS's free-space moves keep them."""
    pick = next((w for w in waypoints if w.name == "pick"), None)
    if pick is None:
        return None
    return RowFront(
        config.planner.row_front_y, CropBox.around(pick.position, config.environment), config.planner.floor_z
    )


@dataclass(frozen=True)
class _LineProfile:
    """A jerk-limited motion along the straight line from where the TCP is to a Cartesian waypoint.

    The controller tracks a reference moving along it (position and velocity): the command is then
    smooth enough for the joints to follow in step, and the TCP keeps to the line the planner checked,
    which chasing a fixed target does not do (the joints lag the commands by their acceleration and
    jerk limits, and a via point is passed with some speed in the old direction).
    """

    start: FloatArray
    direction: FloatArray  # unit
    trajectory: Trajectory1D
    duration: float

    @classmethod
    def start_at(
        cls, kinematics: ArmKinematics, limiter: JointLimiter, waypoint: Waypoint, c: ControllerConfig
    ) -> _LineProfile:
        q, qd, limits = limiter.q, limiter.qd, limiter.limits
        p0 = kinematics.fk(q)[:3, 3]
        goal = np.asarray(waypoint.position, dtype=float)
        length = float(np.linalg.norm(goal - p0))
        direction = (goal - p0) / length if length > 1e-9 else np.zeros(3)
        speed = float(direction @ (kinematics.jacobian(q)[:3] @ qd))
        # The joints must keep up: the line's speed, acceleration and jerk so that no joint needs more than
        # `line_limit_share` of its own, judged at both ends of the line.
        rates = np.maximum(joint_rates(q, direction, kinematics), _end_rates(kinematics, waypoint, q, direction))
        rates = np.maximum(rates, 1e-9)
        share = c.line_limit_share
        v_max = min(c.max_tcp_speed, share * float(np.min(np.asarray(limits.max_velocity) / rates)))
        a_max = min(c.max_tcp_acceleration, share * float(np.min(np.asarray(limits.max_acceleration) / rates)))
        j_max = min(c.max_tcp_jerk, share * float(np.min(np.asarray(limits.max_jerk) / rates)))
        otg, inp, trajectory = Ruckig(1), InputParameter(1), Trajectory1D(1)
        inp.current_position, inp.current_velocity, inp.current_acceleration = (
            [0.0],
            [min(max(speed, 0.0), v_max)],
            [0.0],
        )
        inp.target_position = [length]
        inp.target_velocity = [0.0 if waypoint.stop else min(c.via_speed, v_max)]
        inp.target_acceleration = [0.0]
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v_max], [a_max], [j_max]
        if otg.calculate(inp, trajectory) not in (Result.Working, Result.Finished):
            raise RuntimeError(f"ruckig refused the line profile to {waypoint.name}")  # a bug: the input is finite
        return cls(p0, direction, trajectory, float(trajectory.duration))

    def at(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Reference position and velocity at time t (held at the end after the duration)."""
        position, velocity, _ = self.trajectory.at_time(min(t, self.duration))
        return self.start + position[0] * self.direction, (velocity[0] if t < self.duration else 0.0) * self.direction


def _end_rates(kinematics: ArmKinematics, waypoint: Waypoint, q: FloatArray, direction: FloatArray) -> FloatArray:
    """`joint_rates` at the line's far end, in the IK solution there nearest q (zeros if none)."""
    T = kinematics.fk(q)
    T[:3, 3] = waypoint.position
    solutions = kinematics.ik(T, q)
    return joint_rates(solutions[0], direction, kinematics) if len(solutions) else np.zeros(6)


def _target(waypoint: Waypoint, profile: _LineProfile, t: float) -> ControlTarget:
    position, velocity = profile.at(t)
    return ControlTarget(
        (float(position[0]), float(position[1]), float(position[2])),
        waypoint.theta,
        waypoint.holding_truss,
        feedforward=(float(velocity[0]), float(velocity[1]), float(velocity[2])),
        goal=waypoint.position,
        y_up=waypoint.y_up,
    )


def _first_touching(
    q: FloatArray, holding_truss: bool, stems: StemObstacles, kinematics: ArmKinematics, capsules: RobotCapsules
) -> int | None:
    """Index of the first configuration (n, 6) where the arm or the held truss touches a stem (the tick at
    which the controller's collision halt would stop the arm), None if none does."""
    if not len(q) or not len(stems):
        return None
    # Exact only below _TOUCH_EXACT: a clearance above it is one that does not touch, whatever its value.
    touching = np.flatnonzero(clearance(kinematics, q, stems, capsules, holding_truss, _TOUCH_EXACT) <= 0.0)
    return int(touching[0]) if len(touching) else None


def _speed(limiter: JointLimiter) -> float:
    return float(np.max(np.abs(limiter.qd)))


def _passed(out: ControlOutput, c: ControllerConfig) -> bool:
    """A Cartesian via waypoint (the exit) counts as reached with position and angles near."""
    angle = math.radians(c.via_angle_tolerance_deg)
    return out.position_error <= c.via_tolerance and out.tilt_error <= angle and out.yaw_error <= angle


def trajectory_clearance(
    trajectory: Trajectory, kinematics: ArmKinematics, stems: StemObstacles, capsules: RobotCapsules
) -> FloatArray:
    """Per sample (N,): the robot's (and, where held, the truss's) smallest clearance to the stems."""
    return clearance(kinematics, trajectory.q, stems, capsules, trajectory.holding_truss())
