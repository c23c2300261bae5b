"""The task-priority controller (eq. 7-15): one pure tick, its status codes and its safety stages."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from stem_scenes import stem

from harvestd.config import Config
from harvestd.control.collision import RobotCapsules, StemObstacles
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimiter, JointLimits
from harvestd.control.task_priority import (
    ControllerParams,
    ControlTarget,
    StatusCode,
    avoidance_direction,
    avoidance_gain,
    blend_weight,
    control_tick,
    orientation_error,
)
from harvestd.control.transforms import approach_pose, rot_x, rot_z

CONFIG = Config()
KIN = ArmKinematics.from_config(CONFIG)
PARAMS = ControllerParams.from_config(CONFIG)
CAPSULES = RobotCapsules.from_tool_config(CONFIG.tool)
NO_STEMS = StemObstacles([])
PICK = np.array([0.05, -0.52, 0.25])
THETA = math.radians(-40.0)  # a well-conditioned pick pose (away from the wrist singularity)


def pick_configuration(point: np.ndarray = PICK, theta: float = THETA) -> np.ndarray:
    return KIN.ik(approach_pose(point, theta), np.radians(CONFIG.arm.home_deg))[0]


def run(q: np.ndarray, target: ControlTarget, stems: StemObstacles, ticks: int) -> tuple[np.ndarray, list]:
    """Closed loop through the ruckig limiter, as the rollout and the servo loop do."""
    limiter = JointLimiter(JointLimits.from_arm_config(CONFIG.arm), 0.008, q)
    outputs = []
    for _ in range(ticks):
        out = control_tick(q, target, stems, KIN, PARAMS, CAPSULES)
        outputs.append(out)
        if out.status == StatusCode.CONVERGED:
            break
        q = limiter.step_velocity(out.qd)
    return q, outputs


def test_eq12_orientation_error_is_the_rotation_to_the_target():
    R_target = approach_pose(PICK, THETA)[:3, :3]
    small = np.array([0.01, -0.02, 0.015])
    rotated = rot_z(small[2]) @ rot_x(small[0]) @ np.eye(3)
    R_current = (rotated @ np.diag([1.0, 1.0, 1.0])).T @ R_target  # rotate back by roughly `small`
    e = orientation_error(R_current, R_target)
    assert np.linalg.norm(e) == pytest.approx(np.linalg.norm([small[0], small[2]]), rel=0.05)
    assert np.allclose(orientation_error(R_target, R_target), 0.0)
    yawed = rot_z(0.1) @ R_target
    assert orientation_error(yawed, R_target) == pytest.approx([0.0, 0.0, -math.sin(0.1)], abs=1e-12)


def test_eq7_and_eq15_sigmoids():
    assert avoidance_gain(0.0, PARAMS) == pytest.approx(PARAMS.alpha / (1 + math.exp(-PARAMS.gamma)))
    assert avoidance_gain(PARAMS.sigma / 2, PARAMS) == pytest.approx(PARAMS.alpha / 2)
    assert avoidance_gain(PARAMS.sigma, PARAMS) < 0.01 * PARAMS.alpha
    assert avoidance_gain(-0.01, PARAMS) > avoidance_gain(0.0, PARAMS)  # grows as the gripper goes in
    near, far = blend_weight(0.0, PARAMS), blend_weight(1.0, PARAMS)
    assert near == pytest.approx(min(1.0, PARAMS.alpha2 / (1 + math.exp(-PARAMS.gamma2)) + PARAMS.h))
    assert far == pytest.approx(PARAMS.h, abs=1e-6)  # avoidance first far from the target
    assert blend_weight(PARAMS.sigma2, PARAMS) == pytest.approx(PARAMS.alpha2 / 2 + PARAMS.h)


def test_eq8_avoidance_points_away_from_the_stem_across_the_way_to_the_target():
    tangent = np.array([0.0, 0.0, 1.0])
    to_target = np.array([0.0, -1.0, 0.0])
    for away in (np.array([1.0, 0.0, 0.0]), np.array([-1.0, 0.2, 0.0])):
        u = avoidance_direction(to_target, tangent, away)
        assert np.linalg.norm(u) == pytest.approx(1.0)
        assert u @ away > 0.0 and abs(u @ to_target) < 1e-12 and abs(u @ tangent) < 1e-12
    along = avoidance_direction(np.array([0.0, 0.0, -1.0]), tangent, np.array([0.3, 0.4, 0.5]))
    assert along == pytest.approx([0.6, 0.8, 0.0])  # the way to the target runs along the stem: straight away


def test_converges_on_an_obstacle_free_target():
    q_goal = pick_configuration()
    q0 = q_goal + np.array([0.15, -0.1, 0.12, 0.1, 0.2, 0.05])
    target = ControlTarget(tuple(PICK), THETA)
    q, outputs = run(q0, target, NO_STEMS, 1500)
    assert outputs[-1].status == StatusCode.CONVERGED
    T = KIN.fk(q)
    assert np.linalg.norm(T[:3, 3] - PICK) <= PARAMS.position_tolerance
    assert abs(math.asin(T[2, 2])) <= PARAMS.angle_tolerance  # the approach axis is horizontal
    assert np.allclose(T[:3, 2], approach_pose(PICK, THETA)[:3, 2], atol=0.02)
    errors = [o.position_error for o in outputs]
    assert errors[-1] < 0.05 * errors[0]
    assert max(float(np.max(np.abs(o.qd) / PARAMS.max_joint_speed)) for o in outputs) <= 1.0 + 1e-9


def test_moves_the_gripper_away_from_a_stem_inside_sigma():
    q = pick_configuration()
    T = KIN.fk(q)
    sensing = T[:3, 3] - PARAMS.d3 * T[:3, 2]
    side = np.cross(T[:3, 2], [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    gap = 0.015  # gripper surface to stem surface at the sensing point: well inside sigma
    axis = sensing + side * (CONFIG.tool.radius + 0.006 + gap)
    stems = StemObstacles([stem(float(axis[0]), float(axis[1]), z=float(axis[2]), radius=0.006)])
    far_target = ControlTarget(tuple(T[:3, 3] + 0.3 * T[:3, 2] * -1.0), THETA)  # far: lambda ~ h, avoidance first
    out = control_tick(q, far_target, stems, KIN, PARAMS)
    assert out.sensing_clearance == pytest.approx(gap, abs=1e-4)
    assert out.avoidance_speed == pytest.approx(avoidance_gain(gap, PARAMS), rel=1e-6)
    assert out.status == StatusCode.AVOIDING
    # Moving the yaw alone (the null space) turns the gripper away: the clearance grows along the command.
    q_after, outputs = run(q, ControlTarget(tuple(T[:3, 3]), THETA), stems, 40)
    assert outputs[0].sensing_clearance > 0
    after = stems.nearest_stem_point(KIN.fk(q_after)[:3, 3] - PARAMS.d3 * KIN.fk(q_after)[:3, 2])
    assert after.clearance - CONFIG.tool.radius >= outputs[0].sensing_clearance - 1e-4
    no_avoid = dataclasses.replace(PARAMS, alpha=0.0)
    assert control_tick(q, far_target, stems, KIN, no_avoid).avoidance_speed == 0.0


def test_joint_speed_scaling_keeps_the_direction():
    q = pick_configuration()
    target = ControlTarget(tuple(PICK + np.array([0.0, 0.4, 0.1])), THETA)
    fast = dataclasses.replace(PARAMS, max_tcp_speed=10.0, max_tcp_acceleration=100.0, position_gain=100.0)
    slow = dataclasses.replace(fast, max_joint_speed=(0.2,) * 6)
    a = control_tick(q, target, NO_STEMS, KIN, fast).qd
    b = control_tick(q, target, NO_STEMS, KIN, slow).qd
    assert np.max(np.abs(b)) == pytest.approx(0.2)
    assert np.allclose(a / np.linalg.norm(a), b / np.linalg.norm(b))


def test_a_joint_at_its_limit_does_not_move_further():
    q = pick_configuration()
    limited = dataclasses.replace(PARAMS, upper=tuple(float(v) for v in q), limit_margin=math.radians(1.0))
    target = ControlTarget(tuple(PICK + np.array([0.1, 0.1, 0.1])), THETA + 0.3)
    out = control_tick(q, target, NO_STEMS, KIN, limited)
    assert out.status == StatusCode.JOINT_LIMIT
    assert np.all(out.qd <= 1e-12)
    free = control_tick(q, target, NO_STEMS, KIN, PARAMS)
    assert np.any(free.qd > 1e-6)  # without the limit it would have moved some joint up


def test_halts_when_the_arm_touches_a_modelled_stem():
    q = pick_configuration()
    T = KIN.fk(q)
    middle = T[:3, 3] - 0.12 * T[:3, 2]
    stems = StemObstacles([stem(float(middle[0]), float(middle[1]), z=float(middle[2]))])
    out = control_tick(q, ControlTarget(tuple(PICK + np.array([0.0, 0.1, 0.0])), THETA), stems, KIN, PARAMS, CAPSULES)
    assert out.status == StatusCode.COLLISION_RISK
    assert np.all(out.qd == 0.0)
    assert StatusCode.COLLISION_RISK.message.endswith("halted")


def test_near_a_singularity_the_command_is_damped_and_bounded():
    q = np.array([0.3, 0.2, 0.0, 0.4, 0.5, 0.1])  # q3 = 0: the stretched elbow
    T = KIN.fk(q)
    target = ControlTarget(tuple(T[:3, 3] + [0.0, 0.05, 0.0]), THETA)
    out = control_tick(q, target, NO_STEMS, KIN, PARAMS)
    assert out.status == StatusCode.NEAR_SINGULARITY
    assert out.manipulability < PARAMS.singular_threshold
    assert np.all(np.isfinite(out.qd)) and np.all(np.abs(out.qd) <= np.asarray(PARAMS.max_joint_speed) + 1e-9)


def test_status_codes_have_messages():
    assert {code.message for code in StatusCode} and all(code.message for code in StatusCode)
