"""The OMPL baselines: joint-space queries, their time-parameterization, and whole picks on stem scenes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from harvestd.config import Config
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimiter, JointLimits
from harvestd.control.ompl_legs import BASELINES, MotionResolution, plan_leg, seed_process
from harvestd.control.time_parameterization import LIMIT_MARGIN, Dwell, Move, time_parameterize

CONFIG = Config()
LIMITS = JointLimits.from_arm_config(CONFIG.arm)
DT = 0.008
LOWER = np.asarray(LIMITS.lower)
UPPER = np.asarray(LIMITS.upper)


@pytest.fixture(scope="module", autouse=True)
def _seeded() -> None:
    seed_process(7)


def wall_in_joint_space(q: np.ndarray) -> np.ndarray:
    """Free unless joint 1 is near zero while joint 2 is below 1.5 rad: the straight line from -1 to +1 is blocked."""
    return ~((np.abs(q[:, 0]) < 0.3) & (q[:, 1] < 1.5))


RESOLUTION = MotionResolution((1.2, 1.0, 0.8, 0.5, 0.4, 0.3), 0.005)


def assert_within_limits(q: np.ndarray) -> None:
    velocity = np.diff(q, axis=0) / DT
    acceleration = np.diff(q, 2, axis=0) / DT**2
    jerk = np.diff(q, 3, axis=0) / DT**3
    tolerance = 1.0 + 1e-6
    assert np.all(np.abs(velocity) <= np.asarray(LIMITS.max_velocity) * tolerance)
    assert np.all(np.abs(acceleration) <= np.asarray(LIMITS.max_acceleration) * tolerance)
    assert np.all(np.abs(jerk) <= np.asarray(LIMITS.max_jerk) * tolerance)
    assert np.all(q >= LOWER) and np.all(q <= UPPER)


def test_motion_resolution_bounds_every_robot_point() -> None:
    kinematics = ArmKinematics.from_config(CONFIG)
    reach = 0.119 + 0.266 + 0.2565 + 0.1025 + 0.094 + 0.24
    resolution = MotionResolution((reach,) * 6, 0.01)
    rng = np.random.default_rng(3)
    for _ in range(5):
        a, b = rng.uniform(-2.0, 2.0, (2, 6))
        states = resolution.interpolate(a, b)
        assert np.allclose(states[0], a) and np.allclose(states[-1], b)
        tips = np.array([kinematics.fk(q)[:3, 3] for q in states])
        assert np.max(np.linalg.norm(np.diff(tips, axis=0), axis=1)) <= 0.01
    dense, owner = resolution.densify(np.stack([a, b, a]))
    assert owner[0] == 0 and set(owner[1:]) == {1, 2} and np.allclose(dense[-1], a)


@pytest.mark.parametrize("planner", BASELINES)
def test_each_planner_goes_around_a_joint_space_wall(planner: str) -> None:
    start, goal = -np.ones(6), np.ones(6)
    assert not wall_in_joint_space(RESOLUTION.interpolate(start, goal)).all()  # the straight line is blocked
    leg = plan_leg(planner, start, goal, wall_in_joint_space, LOWER, UPPER, RESOLUTION, 5.0, 0.05, 0.1)
    assert leg.ok, leg.reason
    assert leg.path is not None
    assert np.array_equal(leg.path[0], start) and np.array_equal(leg.path[-1], goal)
    dense, _ = RESOLUTION.densify(leg.path)
    assert wall_in_joint_space(dense).all()
    assert leg.nodes >= 2
    assert leg.solve_time_s > 0.0


def test_a_colliding_goal_is_reported_not_planned() -> None:
    leg = plan_leg("rrtconnect", -np.ones(6), np.zeros(6), wall_in_joint_space, LOWER, UPPER, RESOLUTION, 1.0, 0.0, 0.1)
    assert not leg.ok
    assert leg.reason == "the goal configuration collides"


def test_an_enclosed_goal_times_out() -> None:
    def boxed_in(q: np.ndarray) -> np.ndarray:
        distance = np.linalg.norm(q - 1.0, axis=1)
        return (distance < 0.2) | (distance > 0.4)

    leg = plan_leg("rrtconnect", -np.ones(6), np.ones(6), boxed_in, LOWER, UPPER, RESOLUTION, 0.2, 0.0, 0.1)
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
    assert_within_limits(trajectory.q)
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
