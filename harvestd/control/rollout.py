"""The OPS trajectory: the task-priority controller run closed-loop at the servo rate on an ideal arm.

Each 8 ms tick the controller (`task_priority.control_tick`) computes a joint velocity toward the
current waypoint; `JointLimiter.step_velocity` turns it into the next joint position within the speed,
acceleration, jerk and position limits (the servo loop uses the same class), and the ideal arm is
where the limiter says. Phases, as the plan file labels them:

- approach: q_init -> entry (in joint space, to the configuration the planner chose; passed
  through) -> pick (Cartesian, converged within the position and angle tolerances);
- cut: braking to rest and holding for `tool.cut_dwell_s` at the pick pose;
- retract: holding the truss, -> lift (if any) -> exit, passed through;
- place: -> the place pose (in joint space), converged, then braking to rest.

A waypoint not reached within `controller.segment_timeout_s`, or a tick where the arm or the held
truss touches a modelled stem (the controller halts), ends the rollout unsuccessfully; the samples so
far are kept for diagnosis.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.config import Config
from harvestd.control.collision import RobotCapsules, StemObstacles, clearance
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimiter, JointLimits
from harvestd.control.ops import Phase, Waypoint
from harvestd.control.task_priority import ControllerParams, ControlTarget, StatusCode, control_tick

FloatArray = NDArray[np.float64]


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
    capsules = RobotCapsules.from_tool_config(config.tool)
    dt = 1.0 / config.servo.rate_hz
    limiter = JointLimiter(JointLimits.from_arm_config(config.arm), dt, np.asarray(q_init, dtype=float))
    q = limiter.q
    samples: list[FloatArray] = [q]
    phases: list[str] = [Phase.APPROACH.value]
    statuses: Counter[str] = Counter()
    segments: list[tuple[str, float]] = []
    pick_error, pick_tilt = math.inf, math.inf
    timeout = math.ceil(c.segment_timeout_s / dt)
    via_angle = math.radians(c.via_angle_tolerance_deg)
    via_joint = math.radians(c.via_joint_tolerance_deg)

    def finish(ok: bool, reason: str | None) -> RolloutResult:
        trajectory = Trajectory(dt, np.array(samples), tuple(phases))
        return RolloutResult(
            ok, reason, trajectory, dict(statuses), tuple(segments), pick_error, pick_tilt, time.perf_counter() - start
        )

    for waypoint in waypoints:
        target = ControlTarget(
            waypoint.position,
            waypoint.theta,
            waypoint.holding_truss,
            0.0 if waypoint.stop else c.via_speed,
            waypoint.joints,
        )
        for tick in range(timeout + 1):
            out = control_tick(q, target, stems, kinematics, params, capsules)
            statuses[out.status.name] += 1
            if (
                waypoint.stop
                and out.status == StatusCode.CONVERGED
                and float(np.max(np.abs(limiter.qd))) <= c.settle_speed
            ):
                break
            if not waypoint.stop and (
                out.joint_error <= via_joint
                if waypoint.joints is not None
                else out.position_error <= c.via_tolerance
                and out.tilt_error <= via_angle
                and out.yaw_error <= via_angle
            ):
                break
            if out.status == StatusCode.COLLISION_RISK:
                return finish(False, f"{waypoint.name}: {out.status.message}")
            if tick == timeout:
                return finish(
                    False,
                    f"{waypoint.name} not reached in {c.segment_timeout_s:g} s "
                    f"({out.position_error * 1000:.1f} mm, {math.degrees(max(out.tilt_error, out.yaw_error)):.1f} deg "
                    f"away; {out.status.message})",
                )
            q = limiter.step_velocity(out.qd)
            samples.append(q)
            phases.append(waypoint.phase.value)
        segments.append((waypoint.name, tick * dt))
        if waypoint.name == "pick":
            T = kinematics.fk(q)
            pick_error = float(np.linalg.norm(T[:3, 3] - np.asarray(waypoint.position)))
            pick_tilt = abs(math.asin(max(-1.0, min(1.0, float(T[2, 2])))))
            for _ in range(max(1, round(config.tool.cut_dwell_s / dt))):
                q = limiter.step_stop()
                samples.append(q)
                phases.append(Phase.CUT.value)
        if waypoint.phase == Phase.PLACE and waypoint.stop:
            while not limiter.at_rest:
                q = limiter.step_stop()
                samples.append(q)
                phases.append(Phase.PLACE.value)
    return finish(True, None)


def trajectory_clearance(
    trajectory: Trajectory, kinematics: ArmKinematics, stems: StemObstacles, capsules: RobotCapsules
) -> FloatArray:
    """Per sample (N,): the robot's (and, where held, the truss's) smallest clearance to the stems."""
    return clearance(kinematics, trajectory.q, stems, capsules, trajectory.holding_truss())
