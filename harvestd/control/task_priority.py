"""The real-time controller of the paper's section 2 (eq. 7-15): one pure function per 8 ms tick.

`control_tick(q, target, obstacles, kinematics, params)` returns the joint velocity command and a
status code, like moveit_servo's core: no I/O, no state, no threads.

Main task (eq. 10-12). The pick needs five degrees of freedom: the TCP position and the two tilts
that keep the approach axis horizontal and the blades level; the yaw about the vertical is free.
With the TCP Jacobian `J` (rows [linear; angular], base axes), `J_d` is its first five rows and the
task velocity is `y_d = [v; w_x; w_y]` with `e_p = p_c - p_d` (eq. 12): `v = -k_p e_p` shaped to the
speed and (jerk-aware) deceleration limits for a fixed target, or `v = v_ref - k_p e_p` for a target
moving along a planned line with velocity `v_ref` (the rollout's straight moves); `w = k_o e_o` with
the orientation error of eq. 12,
`e_o = (n_c × n_d + o_c × o_d + a_c × a_d) / 2`, the rotation (base frame, to first order) that turns
the current tool axes n, o, a into the target's. Then `qd = J_d^+ y_d + (I - J_d^+ J_d) qd_h`, with a
damped least-squares inverse where `sqrt(det(J_d J_d^T))` drops below `singular_threshold`
(damping growing to `damping` at the singularity).

Null space (eq. 13-15). `qd_h = lambda qd_1 + (1 - lambda) qd_2`. For a 6-joint arm the null space
of the 5-DOF task is one-dimensional (turning the gripper about the vertical through its tip), so both
sub-tasks are yaw rates of that one motion, and they are blended as such: the yaw turns at
`lambda r_1 + (1 - lambda) r_2`. The main task's least-norm solution `J_d^+ y_d` turns the yaw as well
(it does not know the yaw is free: at 0.35 m/s that drifts ~15 degrees, swinging the gripper's body
sideways by several centimetres); that share is cancelled through the null-space-restricted row
`J_Y N` (N = I - J_d^+ J_d), the usual form of task priority:
- `r_1 = k_yaw delta_z` (eq. 13) turns the yaw toward the target's theta (delta_z: the z component of
  e_o; J_Y: the angular-z row of J);
- `r_2`, the yaw rate of `(J_ob N)^+ v_ob` (eq. 9, 14), moves the execution point (the origin of DH
  frame 6, on joint 6's axis) with
  the avoidance velocity of eq. 7: `v_ob = alpha / (1 + exp(gamma (2 d / sigma - 1))) A u`, where
  `d` is the clearance of the gripper's surface at the sensing point (on the approach axis `d3`
  behind the tip) from the nearest stem's surface, `u = (p_d - p_c) × t / |...|` with `t` the stem's
  tangent at its nearest point p_ob (sideways to both the stem and the way to the target), and
  A = ±1 (eq. 8) so that `v_ob` points away from the stem (`A u . (p_r - p_ob) >= 0`). The paper writes
  the exponent as `(2 d / sigma - 1) gamma / sigma`; dividing once more by sigma would give it units
  of 1/m, so it is read as the dimensionless `gamma (2 d / sigma - 1)`: full speed at contact, half at
  d = sigma / 2, nothing beyond sigma. `p_p` of eq. 7 is read as the TCP position p_c.
- `lambda = alpha2 / (1 + exp(gamma2 (|e_p| / sigma2 - 1))) + h` (eq. 15, with gamma2 where the
  typesetting repeats alpha2), clipped to [0, 1]: avoidance first far from the target, attitude first
  near it.

Safety stages, in this order: tool speed cap (in the task velocity), joint speed scaling (the whole
command scaled so no joint exceeds its limit: the direction is kept), joint-limit halt (a joint within
`limit_margin` of a limit may not move further toward it), collision halt (no motion while a capsule
of the robot or the held truss touches a modelled stem).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.config import Config
from harvestd.control.collision import NearestStemPoint, RobotCapsules, SegmentStemDistances, StemObstacles
from harvestd.control.kinematics import ArmKinematics

FloatArray = NDArray[np.float64]

EXECUTION_FRAME = 6  # the execution point: the origin of DH frame 6 (on joint 6's axis)
_YAW_DAMPING = 0.1  # damped inverse of J_Y N: rad/s of yaw per rad/s of joint motion below which it fades
_FEEDBACK_HEADROOM = 1.2  # a tracked reference may be commanded this much above max_tcp_speed to catch up


class StatusCode(IntEnum):
    """Why the controller commanded what it did this tick (most severe first when several apply)."""

    CONVERGED = 0
    MOVING = 1
    AVOIDING = 2
    NEAR_SINGULARITY = 3
    JOINT_LIMIT = 4
    COLLISION_RISK = 5

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    StatusCode.CONVERGED: "at the target: position and approach axis within tolerance",
    StatusCode.MOVING: "moving to the target",
    StatusCode.AVOIDING: "turning the gripper away from a nearby stem",
    StatusCode.NEAR_SINGULARITY: "near a singularity: damped, slower motion",
    StatusCode.JOINT_LIMIT: "a joint is at its limit: motion toward it halted",
    StatusCode.COLLISION_RISK: "the arm or the held truss touches a modelled stem: halted",
}


@dataclass(frozen=True)
class ControlTarget:
    """Where the TCP should go: position, approach yaw (tool z = a(theta) horizontal, tool y down or up).

    The free-space transfers between the waypoints given in joints are no task of this controller: the
    rollout moves them in joint space with ruckig, so the arm arrives in the posture the planner chose.
    """

    position: tuple[float, float, float]
    theta: float
    holding_truss: bool = False
    arrival_speed: float = 0.0  # m/s allowed on arrival: 0 to stop there
    feedforward: tuple[float, float, float] | None = None  # m/s: the velocity of a moving reference (position)
    goal: tuple[float, float, float] | None = None  # where a moving reference ends (eq. 7's p_d, eq. 15's e_p)
    y_up: bool = False  # the tool's y axis straight up rather than down (the gripper is symmetric about it)

    def rotation(self) -> FloatArray:
        s, c = math.sin(self.theta), math.cos(self.theta)
        k = 1.0 if self.y_up else -1.0  # tool y's z component
        return np.array([[k * c, 0.0, s], [k * s, 0.0, -c], [0.0, k, 0.0]])  # columns: y × z, y, a(theta)


@dataclass(frozen=True)
class ControllerParams:
    """The controller's parameters, with the paper's names (see the module docstring)."""

    alpha: float  # eq. 7 alpha_1: peak avoidance speed, m/s
    gamma: float  # eq. 7 gamma_1: steepness of the avoidance sigmoid
    sigma: float  # eq. 7 sigma_1: clearance within which avoidance acts, m
    alpha2: float  # eq. 15: peak of lambda before the bias
    gamma2: float  # eq. 15: steepness of lambda
    sigma2: float  # eq. 15: position error at which lambda switches, m
    h: float  # eq. 15: bias of lambda
    d3: float  # sensing point: this far behind the tip on the approach axis, m
    position_gain: float  # 1/s
    orientation_gain: float  # 1/s
    yaw_gain: float  # 1/s
    max_tcp_speed: float  # m/s
    max_tcp_acceleration: float  # m/s^2: the deceleration planned into the approach of a target
    max_angular_speed: float  # rad/s
    damping: float
    singular_threshold: float
    position_tolerance: float  # m
    angle_tolerance: float  # rad
    limit_margin: float  # rad
    jerk_time: float  # s: how long the limiter takes to reach full deceleration (acceleration / jerk)
    tool_length: float
    gripper_radius: float
    max_joint_speed: tuple[float, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]

    @classmethod
    def from_config(cls, config: Config) -> ControllerParams:
        c, arm = config.controller, config.arm
        return cls(
            alpha=c.alpha,
            gamma=c.gamma,
            sigma=c.sigma,
            alpha2=c.alpha2,
            gamma2=c.gamma2,
            sigma2=c.sigma2,
            h=c.h,
            d3=c.d3,
            position_gain=c.position_gain,
            orientation_gain=c.orientation_gain,
            yaw_gain=c.yaw_gain,
            max_tcp_speed=c.max_tcp_speed,
            max_tcp_acceleration=c.max_tcp_acceleration,
            max_angular_speed=c.max_angular_speed,
            damping=c.damping,
            singular_threshold=c.singular_threshold,
            position_tolerance=c.position_tolerance,
            angle_tolerance=math.radians(c.angle_tolerance_deg),
            limit_margin=math.radians(c.limit_margin_deg),
            jerk_time=max(a / j for a, j in zip(arm.joint_max_acceleration, arm.joint_max_jerk, strict=True)),
            tool_length=config.tool.length,
            gripper_radius=config.tool.radius,
            max_joint_speed=tuple(arm.joint_max_speed),
            lower=tuple(math.radians(v) for v in arm.joint_lower_limit_deg),
            upper=tuple(math.radians(v) for v in arm.joint_upper_limit_deg),
        )


@dataclass(frozen=True)
class ControlOutput:
    qd: FloatArray  # (6,) joint velocity command, rad/s
    status: StatusCode
    position_error: float  # |e_p|, m
    tilt_error: float  # |(e_o)_x,y|, rad
    yaw_error: float  # |(e_o)_z|, rad
    blend: float  # lambda of eq. 15
    avoidance_speed: float  # |v_ob|, m/s
    sensing_clearance: float  # gripper surface at the sensing point to the nearest stem surface, m (inf: none)
    manipulability: float  # sqrt(det(J_d J_d^T))


def control_tick(
    q: ArrayLike,
    target: ControlTarget,
    obstacles: StemObstacles,
    kinematics: ArmKinematics,
    params: ControllerParams,
    capsules: RobotCapsules | None = None,
) -> ControlOutput:
    """One tick: joint velocities toward `target` with the null-space yaw and obstacle tasks.

    `capsules` enables the collision halt (the robot's and, when held, the truss's clearance).
    """
    q = np.asarray(q, dtype=float)
    T = kinematics.fk(q)
    p_c, R_c = T[:3, 3], T[:3, :3]
    p_d = np.asarray(target.position, dtype=float)
    R_d = target.rotation()

    # Eq. 12: position and orientation errors.
    e_p = p_c - p_d
    e_o = orientation_error(R_c, R_d)
    distance = float(np.linalg.norm(e_p))
    tilt = float(np.linalg.norm(e_o[:2]))
    yaw = abs(float(e_o[2]))

    # A moving reference ends at the goal: eq. 7's p_d and eq. 15's e_p refer to it.
    p_goal = p_d if target.goal is None else np.asarray(target.goal, dtype=float)
    to_goal = float(np.linalg.norm(p_goal - p_c))

    # One collision query a tick: the robot's capsules and the sensing point.
    p_r = p_c - params.d3 * R_c[:, 2]
    nearest, touching = _collision_query(q, p_r, target.holding_truss, obstacles, kinematics, capsules)

    avoidance_speed, clearance, near_singular = 0.0, math.inf, False
    # Eq. 11: the 5-DOF task velocity.
    v = _linear_velocity(p_c, p_d, target, params)
    w = params.orientation_gain * e_o[:2]
    w_norm = float(np.linalg.norm(w))
    if w_norm > params.max_angular_speed:
        w *= params.max_angular_speed / w_norm
    y_d = np.concatenate((v, w))

    # Eq. 10 with damped least squares near singularities.
    J = kinematics.jacobian(q)
    J_d = J[:5]
    JJt = J_d @ J_d.T
    manipulability = math.sqrt(max(float(np.linalg.det(JJt)), 0.0))
    near_singular = manipulability < params.singular_threshold
    damping2 = params.damping**2 * (1.0 - (manipulability / params.singular_threshold) ** 2) if near_singular else 0.0
    J_d_pinv = J_d.T @ np.linalg.inv(JJt + damping2 * np.eye(5))
    null = np.eye(6) - J_d_pinv @ J_d

    # Eq. 13: the yaw rate toward theta.
    yaw_rate = params.yaw_gain * e_o[2]

    # Eq. 7-9, 14: obstacle avoidance at the execution point.
    qd_avoid: NDArray[np.floating[Any]] = np.zeros(6)
    if nearest is not None:
        clearance = nearest.clearance - params.gripper_radius
        gain = avoidance_gain(clearance, params)
        if gain > 1e-6:
            v_ob = gain * avoidance_direction(p_goal - p_c, nearest.tangent, p_r - nearest.point)
            avoidance_speed = float(np.linalg.norm(v_ob))
            J_ob = kinematics.point_jacobian(q, EXECUTION_FRAME, np.zeros(3)) @ null
            qd_avoid = np.linalg.lstsq(J_ob, v_ob, rcond=1e-6)[0]

    # Eq. 15: the blend, as the yaw rate of the whole motion. The main task's own least-norm solution
    # turns the yaw too (it does not know the yaw is free); that share is cancelled through the
    # null-space-restricted row J_Y N, so the yaw turns at the blended rate and no faster.
    blend = blend_weight(to_goal, params)
    wanted = blend * yaw_rate + (1.0 - blend) * float(J[5] @ qd_avoid)
    wanted = min(max(wanted, -params.max_angular_speed), params.max_angular_speed)
    primary = J_d_pinv @ y_d
    J_yaw = J[5] @ null
    # Damped: where the yaw is nearly out of the null space (the wrist singularity), J_Y N -> 0.
    command = primary + J_yaw * ((wanted - float(J[5] @ primary)) / (float(J_yaw @ J_yaw) + _YAW_DAMPING**2))

    # Safety stages: joint speed scaling, joint-limit halt, collision halt.
    peak = float(np.max(np.abs(command) / np.asarray(params.max_joint_speed)))
    if peak > 1.0:
        command = command / peak
    lower, upper = np.asarray(params.lower), np.asarray(params.upper)
    at_limit = ((q <= lower + params.limit_margin) & (command < 0.0)) | (
        (q >= upper - params.limit_margin) & (command > 0.0)
    )
    command = np.where(at_limit, 0.0, command)
    if touching:
        command = np.zeros(6)

    converged = distance <= params.position_tolerance and max(tilt, yaw) <= params.angle_tolerance
    if touching:
        status = StatusCode.COLLISION_RISK
    elif at_limit.any():
        status = StatusCode.JOINT_LIMIT
    elif converged:
        status = StatusCode.CONVERGED
    elif near_singular:
        status = StatusCode.NEAR_SINGULARITY
    elif (1.0 - blend) * avoidance_speed > 0.1 * params.alpha:
        status = StatusCode.AVOIDING
    else:
        status = StatusCode.MOVING
    return ControlOutput(
        qd=command,
        status=status,
        position_error=distance,
        tilt_error=tilt,
        yaw_error=yaw,
        blend=blend,
        avoidance_speed=avoidance_speed,
        sensing_clearance=clearance,
        manipulability=manipulability,
    )


def joint_rates(q: ArrayLike, direction: ArrayLike, kinematics: ArmKinematics) -> FloatArray:
    """|qd| (6,) per m/s of TCP speed along `direction` with the tilts and the yaw held: what a straight
    Cartesian move asks of each joint here (its speed, acceleration and jerk limits divided by these
    bound the move's)."""
    J = kinematics.jacobian(np.asarray(q, dtype=float))
    J_d = J[:5]
    J_d_pinv = J_d.T @ np.linalg.inv(J_d @ J_d.T + 1e-9 * np.eye(5))
    primary = J_d_pinv @ np.concatenate((np.asarray(direction, dtype=float), np.zeros(2)))
    J_yaw = J[5] @ (np.eye(6) - J_d_pinv @ J_d)
    rates = primary - J_yaw * (float(J[5] @ primary) / (float(J_yaw @ J_yaw) + _YAW_DAMPING**2))
    speeds: FloatArray = np.abs(rates)
    return speeds


def _collision_query(
    q: FloatArray,
    sensing_point: FloatArray,
    holding_truss: bool,
    obstacles: StemObstacles,
    kinematics: ArmKinematics,
    capsules: RobotCapsules | None,
) -> tuple[NearestStemPoint | None, bool]:
    """The stem nearest the sensing point, and whether any capsule touches a stem (with `capsules`)."""
    if not len(obstacles):
        return None, False
    if capsules is None:
        return obstacles.nearest_stem_point(sensing_point), False
    a, b = capsules.segments(kinematics.frame_poses(q), holding_truss)
    result = obstacles.segment_distances(np.vstack((a, sensing_point)), np.vstack((b, sensing_point)))
    surface = result.distance[:-1] - obstacles.radii - capsules.radii(holding_truss)[:, None]
    point = SegmentStemDistances(
        result.distance[-1], result.segment_point[-1], result.stem_point[-1], result.tangent[-1]
    )
    return obstacles.nearest_of(point), bool(surface.min() <= 0.0)


def braking_speed(distance: float, arrival_speed: float, acceleration: float, jerk_time: float) -> float:
    """The speed from which a jerk-limited stop (deceleration `acceleration`, reached after `jerk_time`)
    ends `distance` further at `arrival_speed`: v solves v^2 / 2a + v tau / 2 = d + v_end^2 / 2a.

    Planning the approach with plain v = sqrt(2 a d) overshoots by about v tau / 2 under the limiter's jerk
    limit; this keeps the arrival on target.
    """
    a, tau = acceleration, jerk_time
    budget = distance + arrival_speed**2 / (2.0 * a)
    return a * (-0.5 * tau + math.sqrt(0.25 * tau * tau + 2.0 * budget / a))


def _linear_velocity(p_c: FloatArray, p_d: FloatArray, target: ControlTarget, params: ControllerParams) -> FloatArray:
    """The TCP velocity: with `target.feedforward` (a reference moving along a planned profile), that
    velocity plus the position error fed back; else straight at the target, capped and braking."""
    error = p_d - p_c
    if target.feedforward is not None:
        v = np.asarray(target.feedforward, dtype=float) + params.position_gain * error
        speed = float(np.linalg.norm(v))
        limit = params.max_tcp_speed * _FEEDBACK_HEADROOM
        return v * (limit / speed) if speed > limit else v
    distance = float(np.linalg.norm(error))
    if distance < 1e-12:
        return np.zeros(3)
    return error / distance * _approach_speed(distance, target.arrival_speed, params)


def _approach_speed(distance: float, arrival_speed: float, params: ControllerParams) -> float:
    """TCP speed toward a target `distance` away: capped, decelerating at max_tcp_acceleration to arrive at
    `arrival_speed`, and, for a target to stop at, proportional to the error at the end."""
    braking = braking_speed(distance, arrival_speed, params.max_tcp_acceleration, params.jerk_time)
    speed = min(params.max_tcp_speed, braking)
    if arrival_speed <= 0.0:
        speed = min(speed, params.position_gain * distance)
    return speed


def orientation_error(R_current: FloatArray, R_target: FloatArray) -> FloatArray:
    """Eq. 12: (n_c × n_d + o_c × o_d + a_c × a_d) / 2, the rotation (base frame, to first order) from the
    current tool axes (columns of R_current) to the target's."""
    n, o, a = (_cross(R_current[:, i], R_target[:, i]) for i in range(3))
    return 0.5 * (n + o + a)


def avoidance_gain(clearance: float, params: ControllerParams) -> float:
    """Eq. 7's speed: alpha / (1 + exp(gamma (2 d / sigma - 1))) at clearance d."""
    return params.alpha / (1.0 + math.exp(min(params.gamma * (2.0 * clearance / params.sigma - 1.0), 50.0)))


def blend_weight(position_error: float, params: ControllerParams) -> float:
    """Eq. 15's lambda: alpha2 / (1 + exp(gamma2 (|e_p| / sigma2 - 1))) + h, clipped to [0, 1]."""
    weight = params.alpha2 / (1.0 + math.exp(min(params.gamma2 * (position_error / params.sigma2 - 1.0), 50.0)))
    return min(max(weight + params.h, 0.0), 1.0)


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """a × b for 3-vectors (numpy's cross is slow on tiny arrays)."""
    return np.array((a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]))


def avoidance_direction(to_target: FloatArray, tangent: FloatArray, away: FloatArray) -> FloatArray:
    """Eq. 7-8: unit (to_target × tangent), signed to point away from the stem (A); if to_target runs
    along the stem, straight away from it."""
    u = _cross(to_target, tangent)
    norm = float(np.linalg.norm(u))
    if norm < 1e-9:
        u = away - (away @ tangent) * tangent
        norm = float(np.linalg.norm(u))
        return u / norm if norm > 1e-12 else np.zeros(3)
    u /= norm
    return u if float(u @ away) >= 0.0 else -u
