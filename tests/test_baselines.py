"""The OMPL baselines: joint-space queries, their time-parameterization, and whole picks on stem scenes."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from stem_scenes import sample_cloud

from harvestd.benchmarking.truth.judge import TruthJudge
from harvestd.config import Config
from harvestd.control.baselines import (
    BaselinePool,
    BaselineQuery,
    PickTask,
    plan_pick_in_worker,
    plan_with_ompl,
)
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimiter, JointLimits
from harvestd.control.ompl_legs import BASELINES, plan_leg, seed_process
from harvestd.control.swept_check import SweptCheck, lever_arms
from harvestd.control.time_parameterization import LIMIT_MARGIN, Dwell, Move, limit_violation, time_parameterize
from harvestd.vision.stems import StemCurve

CONFIG = Config()
LIMITS = JointLimits.from_arm_config(CONFIG.arm)
DT = 0.008
LOWER = np.asarray(LIMITS.lower)
UPPER = np.asarray(LIMITS.upper)


@pytest.fixture(scope="module", autouse=True)
def _seeded() -> None:
    seed_process(7)


LEVERS = (1.2, 1.0, 0.8, 0.5, 0.4, 0.3)


def wall_clearance(q: np.ndarray) -> np.ndarray:
    """A joint-space wall: |q1| < 0.3 with q2 < 1.5 collides, so the straight line from -1 to +1 is blocked.

    Signed and 1-Lipschitz in the sweep metric, like a real clearance.
    """
    return np.maximum(LEVERS[0] * (np.abs(q[:, 0]) - 0.3), LEVERS[1] * (q[:, 1] - 1.5))


WALL = SweptCheck(wall_clearance, LEVERS, margin=0.0, step=0.005)


def dense_free(check: SweptCheck, path: np.ndarray, spacing: float = 0.001) -> bool:
    """Every configuration along the polyline, at `spacing` of sweep."""
    for a, b in itertools.pairwise(path):
        count = max(1, int(np.ceil(float(check.sweep(a, b)) / spacing)))
        states = a + np.linspace(0.0, 1.0, count + 1)[:, None] * (b - a)
        if not np.all(check.is_free(states)):
            return False
    return True


def test_lever_arms_bound_how_far_the_tcp_moves() -> None:
    kinematics = ArmKinematics.from_config(CONFIG)
    levers = lever_arms(kinematics.dh.a, kinematics.dh.d, CONFIG.tool.length)
    assert np.all(np.diff(levers) < 0) and levers[-1] == pytest.approx(CONFIG.tool.length)
    rng = np.random.default_rng(3)
    for _ in range(200):
        q = rng.uniform(-3.0, 3.0, 6)
        dq = rng.normal(0.0, 1e-4, 6)
        frames_a, frames_b = kinematics.frame_poses(q), kinematics.frame_poses(q + dq)
        tcp_a, tcp_b = kinematics.fk(q)[:3, 3], kinematics.fk(q + dq)[:3, 3]
        moved = np.append(
            np.linalg.norm(frames_b[3:, :3, 3] - frames_a[3:, :3, 3], axis=1), np.linalg.norm(tcp_b - tcp_a)
        )
        assert moved.max() <= np.dot(levers, np.abs(dq)) * (1 + 1e-6)


def test_swept_check_agrees_with_a_dense_check_and_catches_a_thin_obstacle() -> None:
    rng = np.random.default_rng(5)
    for _ in range(60):
        a, b = rng.uniform(-2.0, 2.0, (2, 6))
        if not np.all(WALL.is_free(np.stack([a, b]))):
            continue
        assert WALL.motion_is_free(a, b) == dense_free(WALL, np.stack([a, b]))

    # A 2 mm slab across the motion, far thinner than the first coarse spacing: still found.
    def slab(q: np.ndarray) -> np.ndarray:
        return np.abs(LEVERS[2] * (q[:, 2] - 0.33)) - 0.001

    thin = SweptCheck(slab, LEVERS, margin=0.0, step=0.0005)
    a, b = np.zeros(6), np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    assert thin.is_free(np.stack([a, b])).all()
    assert not thin.motion_is_free(a, b)
    samples = a + np.linspace(0.0, 1.0, 11)[:, None] * (b - a)  # 10 cm steps: none lands in the slab
    assert thin.is_free(samples).all()
    assert not thin.polyline_is_free(samples).all()


@pytest.mark.parametrize("planner", BASELINES)
def test_each_planner_goes_around_a_joint_space_wall(planner: str) -> None:
    start, goal = -np.ones(6), np.ones(6)
    assert not WALL.motion_is_free(start, goal)
    leg = plan_leg(planner, start, goal, WALL, LOWER, UPPER, 5.0, 0.05, 0.1)
    assert leg.ok, leg.reason
    assert leg.path is not None
    assert np.array_equal(leg.path[0], start) and np.array_equal(leg.path[-1], goal)
    assert dense_free(WALL, leg.path)
    assert leg.nodes >= 2
    assert leg.solve_time_s > 0.0


def test_a_colliding_goal_is_reported_not_planned() -> None:
    leg = plan_leg("rrtconnect", -np.ones(6), np.zeros(6), WALL, LOWER, UPPER, 1.0, 0.0, 0.1)
    assert not leg.ok
    assert leg.reason == "every goal configuration collides"


def test_a_leg_plans_to_whichever_of_its_goals_is_free() -> None:
    goals = np.stack([np.zeros(6), np.ones(6)])  # the first inside the wall, the second beyond it
    leg = plan_leg("rrtconnect", -np.ones(6), goals, WALL, LOWER, UPPER, 5.0, 0.0, 0.1)
    assert leg.ok and leg.path is not None
    assert np.array_equal(leg.path[-1], goals[1]) and dense_free(WALL, leg.path)


def test_an_enclosed_goal_times_out() -> None:
    def shell(q: np.ndarray) -> np.ndarray:
        distance = np.linalg.norm(q - 1.0, axis=1)
        return np.maximum(0.2 - distance, distance - 0.4)

    boxed_in = SweptCheck(shell, (1.0,) * 6, margin=0.0, step=0.005)
    leg = plan_leg("rrtconnect", -np.ones(6), np.ones(6), boxed_in, LOWER, UPPER, 0.2, 0.0, 0.1)
    assert not leg.ok
    assert leg.reason == "no path within the time limit"


POLYLINE = np.array([[0, 0, 0, 0, 0, 0], [1, 0.5, 0, 0, 0, 0], [1, 1, 1, 0, 0, 0], [0, 1, 1, 1, 0, 0.0]])


def program() -> list[Move | Dwell]:
    return [
        Move(POLYLINE, ("approach",) * 3),
        Dwell("cut", 0.5),
        Move(POLYLINE[::-1].copy(), ("retract", "place", "place")),
    ]


def always_free(q: np.ndarray, phase: str) -> np.ndarray:
    return np.ones(len(q), dtype=bool)


def test_blended_trajectory_respects_the_limits_and_passes_the_servo_limiter_unchanged() -> None:
    trajectory = time_parameterize(program(), LIMITS, DT, 0.2, always_free)
    assert limit_violation(trajectory.q, DT, LIMITS) is None
    assert np.allclose(trajectory.q[0], POLYLINE[0]) and np.allclose(trajectory.q[-1], POLYLINE[0])
    assert np.allclose(trajectory.qd[-1], 0.0)
    limiter = JointLimiter(LIMITS, DT, trajectory.q[0])
    for k in range(1, len(trajectory.q)):
        streamed = limiter.step_track(trajectory.q[k], trajectory.qd[k], trajectory.qdd[k])
        assert np.allclose(streamed, trajectory.q[k], atol=1e-9)
    phases = trajectory.phase
    assert phases[0] == "approach" and phases[-1] == "place"
    cut = [i for i, p in enumerate(phases) if p == "cut"]
    assert len(cut) == round(0.5 / DT) and cut == list(range(cut[0], cut[0] + len(cut)))
    assert np.allclose(trajectory.q[cut], POLYLINE[-1])
    assert phases.index("retract") == cut[-1] + 1
    assert 0.9 * LIMIT_MARGIN * min(LIMITS.max_velocity) < np.abs(trajectory.qd).max()  # at full speed


def test_the_limit_check_can_fail() -> None:
    trajectory = time_parameterize(program(), LIMITS, DT, 0.2, always_free)
    too_fast = trajectory.q[::2]  # the same path in half the time
    assert "speed" in (limit_violation(too_fast, DT, LIMITS) or "")
    jolt = trajectory.q.copy()
    jolt[100:, 0] += 0.002
    assert limit_violation(jolt, DT, LIMITS) is not None


def test_blending_is_faster_than_stopping_at_every_via_point() -> None:
    stopping = time_parameterize(program(), LIMITS, DT, 0.0, always_free)
    blending = time_parameterize(program(), LIMITS, DT, 0.2, always_free)
    assert blending.duration_s < stopping.duration_s - 0.3
    # Stopping moves along the polyline: every sample lies on one of its segments.
    approach = stopping.q[[i for i, p in enumerate(stopping.phase) if p == "approach"]]
    assert max(_distance_to_polyline(q, POLYLINE) for q in approach) < 1e-9


def test_a_colliding_blend_shrinks_to_an_exact_stop_at_that_corner() -> None:
    corner = POLYLINE[2]

    def corner_keep_out(q: np.ndarray, phase: str) -> np.ndarray:
        """Anything off the polyline near the middle via point collides."""
        near = np.linalg.norm(q - corner, axis=1) < 0.3
        off = np.array([_distance_to_polyline(x, POLYLINE) > 1e-6 for x in q])
        return ~(near & off)

    trajectory = time_parameterize([Move(POLYLINE, ("approach",) * 3)], LIMITS, DT, 0.2, corner_keep_out)
    assert corner_keep_out(trajectory.q, "approach").all()
    assert np.min(np.linalg.norm(trajectory.q - corner, axis=1)) < 1e-9  # it went through the corner itself
    blended = time_parameterize([Move(POLYLINE, ("approach",) * 3)], LIMITS, DT, 0.2, always_free)
    assert np.min(np.linalg.norm(blended.q - corner, axis=1)) > 0.05


def _distance_to_polyline(q: np.ndarray, polyline: np.ndarray) -> float:
    best = np.inf
    for a, b in itertools.pairwise(polyline):
        t = np.clip(np.dot(q - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(q - (a + t * (b - a)))))
    return best


# Whole picks on a hand-made stem scene, in worker processes.


def vertical_stem(x: float, y: float, radius: float = 0.008) -> StemCurve:
    return StemCurve((x, 0.0, 0.0, 0.0, 0.0), (y, 0.0, 0.0, 0.0, 0.0), (-0.8, 2.0), radius)


SCENE_PICK = np.array([0.05, -0.55, 0.25])
SCENE_STEMS = (vertical_stem(0.05, -0.64), vertical_stem(0.22, -0.60), vertical_stem(-0.13, -0.61))
FAST = dataclasses.replace(
    CONFIG,
    planner=dataclasses.replace(CONFIG.planner, baseline_timeout_s=3.0, baseline_simplify_s=0.1),
)


TASK = PickTask(tuple(np.radians(FAST.arm.home_deg)), tuple(SCENE_PICK), tuple(FAST.planner.place_point))
JUDGE = TruthJudge(FAST)


@pytest.mark.parametrize("planner", BASELINES)
def test_each_baseline_picks_the_hand_made_scene_in_a_worker(planner: str) -> None:
    plan = plan_pick_in_worker(BaselineQuery(planner, SCENE_STEMS, TASK, FAST, seed=3))  # type: ignore[arg-type]
    assert plan.ok, plan.reason
    assert plan.trajectory is not None and plan.nodes >= 2 and plan.plan_time_s > 0.0
    trajectory = plan.trajectory
    assert limit_violation(trajectory.q, DT, LIMITS) is None
    assert np.allclose(trajectory.q[0], TASK.q_init)
    order = [p for i, p in enumerate(trajectory.phase) if i == 0 or trajectory.phase[i - 1] != p]
    assert order == ["approach", "cut", "retract", "place"]
    cut = np.array([p == "cut" for p in trajectory.phase])
    assert plan.q_pick is not None and np.allclose(trajectory.q[cut], plan.q_pick)  # a goal of its own choosing
    assert cut.sum() == round(FAST.tool.cut_dwell_s / DT)
    check = JUDGE.check(trajectory.q, trajectory.phase, SCENE_STEMS, -0.8, SCENE_PICK, TASK.place_point)
    assert check.success, check.reason
    assert plan.cycle_time_s == pytest.approx(trajectory.duration_s + plan.plan_time_s)


def test_the_same_seed_gives_the_same_plan_in_any_worker() -> None:
    query = BaselineQuery("rrtconnect", SCENE_STEMS, TASK, FAST, seed=11)
    first, second = (plan for _, plan in sorted(BaselinePool(2, 120.0).run([query, query]), key=lambda r: r[0]))
    assert first.trajectory is not None and second.trajectory is not None
    assert np.array_equal(first.trajectory.q, second.trajectory.q)
    assert first.nodes == second.nodes


def test_a_pick_that_overruns_its_deadline_is_killed() -> None:
    query = BaselineQuery("prmstar", SCENE_STEMS, TASK, FAST, seed=1)
    [(index, plan)] = BaselinePool(1, deadline_s=0.05).run([query])
    assert index == 0 and not plan.ok
    assert plan.reason is not None and plan.reason.startswith("killed after")


def test_a_baseline_refuses_a_pick_point_out_of_reach_on_its_own() -> None:
    far = dataclasses.replace(TASK, pick_point=(0.0, -1.5, 0.3))
    plan = plan_pick_in_worker(BaselineQuery("rrtconnect", SCENE_STEMS, far, FAST, seed=2))
    assert not plan.ok and plan.reason == "no IK solution within the joint limits at the pick point for any yaw"


def test_plan_with_ompl_goes_from_a_cloud_to_a_checked_pick() -> None:
    cloud = sample_cloud(list(SCENE_STEMS), (SCENE_PICK[2] - 0.35, SCENE_PICK[2] + 0.35), seed=2)
    q_init = np.radians(FAST.arm.home_deg)
    environment, plan = plan_with_ompl("rrtconnect", cloud, SCENE_PICK, q_init, None, FAST, seed=4)
    assert len(environment.stems) == len(SCENE_STEMS)  # the environment model found the three stems
    assert plan.ok, plan.reason
    assert plan.trajectory is not None
    check = JUDGE.check(plan.trajectory.q, plan.trajectory.phase, SCENE_STEMS, -0.8, SCENE_PICK, TASK.place_point)
    assert check.success, check.reason
