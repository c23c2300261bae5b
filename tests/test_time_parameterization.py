"""Blended via-point timing: repairs stay at the corners that need them, exact stops move along the polyline."""

from __future__ import annotations

import numpy as np
import pytest

from harvestd.config import Config
from harvestd.control.limiter import JointLimits
from harvestd.control.time_parameterization import (
    Move,
    limit_violation,
    minimum_duration,
    rest_to_rest,
    time_parameterize,
)

LIMITS = JointLimits.from_arm_config(Config().arm)
DT = 1.0 / Config().servo.rate_hz
# A zig-zag within the joint limits with five inner corners, each 0.6 rad from the next.
ZIGZAG = np.array([[0.45 * k - 1.3, 0.4 * (k % 2), 0.3, -0.2 * (k % 2), 0.1, 0.0] for k in range(7)])


def always_free(q: np.ndarray, phase: str) -> np.ndarray:
    return np.ones(len(q), dtype=bool)


def _distance_to_segment(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    t = np.clip((q - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    return np.linalg.norm(q - a - t[:, None] * (b - a), axis=1)


def _nearest(trajectory_q: np.ndarray, point: np.ndarray) -> float:
    return float(np.min(np.linalg.norm(trajectory_q - point, axis=1)))


def test_only_the_corner_whose_blend_is_not_free_stops():
    blocked = ZIGZAG[3]

    def keep_out(q: np.ndarray, phase: str) -> np.ndarray:
        """Anything off the polyline near the middle corner collides."""
        near = np.linalg.norm(q - blocked, axis=1) < 0.25
        off = np.minimum(_distance_to_segment(q, ZIGZAG[2], ZIGZAG[3]), _distance_to_segment(q, ZIGZAG[3], ZIGZAG[4]))
        return ~(near & (off > 1e-9))

    move = Move(ZIGZAG, ("approach",) * 6)
    free = time_parameterize([move], LIMITS, DT, 0.3, always_free)
    repaired = time_parameterize([move], LIMITS, DT, 0.3, keep_out)
    stopping = time_parameterize([move], LIMITS, DT, 0.0, always_free)
    assert keep_out(repaired.q, "approach").all()
    assert limit_violation(repaired.q, DT, LIMITS) is None
    assert _nearest(repaired.q, blocked) < 1e-9  # an exact stop there
    # The corner before straightens the way into the stop (a blend arrives off the segment); the others
    # stay blended as without the keep-out.
    for corner in (1, 4, 5):
        assert _nearest(repaired.q, ZIGZAG[corner]) > 0.02
    # The corners after the blocked one are timed as before: a repair does not reach past its corner.
    after = np.argmin(np.linalg.norm(repaired.q - blocked, axis=1))
    stop_to_end = repaired.duration_s - after * DT
    assert stop_to_end < 0.9 * (stopping.duration_s - np.argmin(np.linalg.norm(stopping.q - blocked, axis=1)) * DT)
    assert free.duration_s < repaired.duration_s < stopping.duration_s - 0.3


def test_an_exact_stop_runs_straight_even_when_a_joint_barely_moves():
    """Ruckig's phase synchronization falls back to time synchronization (off the segment) when one joint
    moves next to nothing; from rest the motion is timed along the segment instead."""
    a = np.array([-1.0528, 0.0162, 1.7172, -1.44114, -0.1896, 0.00028])
    b = np.array([-1.0064, 0.0436, 1.7443, -1.44199, -0.1430, 0.00093])
    samples = rest_to_rest(a, b, LIMITS, DT)
    assert np.max(_distance_to_segment(samples, a, b)) < 1e-12
    assert np.allclose(samples[-1], b, atol=1e-12)
    assert limit_violation(np.vstack([a, samples]), DT, LIMITS) is None
    timed = time_parameterize([Move(np.stack([a, b]), ("approach",))], LIMITS, DT, 0.3, always_free)
    assert np.allclose(timed.q[1:], samples, atol=1e-12)  # what the polyline's check is told


def test_the_via_points_themselves_colliding_is_an_error():
    def nothing_is_free(q: np.ndarray, phase: str) -> np.ndarray:
        return np.zeros(len(q), dtype=bool)

    try:
        time_parameterize([Move(ZIGZAG, ("approach",) * 6)], LIMITS, DT, 0.3, nothing_is_free)
    except RuntimeError as error:
        assert "not collision-free" in str(error)
    else:
        raise AssertionError("a colliding polyline was timed")


def test_the_minimum_duration_is_the_time_optimal_profile_of_the_slowest_joint():
    """One joint moving far enough to cruise: jerk-limited ramps up and down around a cruise, d/v + v/a + a/j;
    several: the slowest of them alone, which the straight (phase-synchronised) move can only equal or exceed."""
    v, a, j = LIMITS.max_velocity[0], LIMITS.max_acceleration[0], LIMITS.max_jerk[0]
    start = np.zeros(6)
    far = start + np.array([2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert minimum_duration(start, far, LIMITS) == pytest.approx(2.0 / v + v / a + a / j, rel=1e-9)
    for goal in ZIGZAG[1:]:
        alone = max(minimum_duration(ZIGZAG[0], np.where(np.arange(6) == k, goal, ZIGZAG[0]), LIMITS) for k in range(6))
        together = minimum_duration(ZIGZAG[0], goal, LIMITS)
        assert together == pytest.approx(alone, abs=1e-6)
        assert together <= len(rest_to_rest(ZIGZAG[0], goal, LIMITS, DT)) * DT + 1e-9


def _on_segment(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return _distance_to_segment(q, a, b) < 1e-9


def test_a_final_line_is_entered_at_speed_and_followed_exactly_to_rest():
    """The last stretch of an approach: not blended into, but entered moving along it and run straight."""
    vias, goal = ZIGZAG[:4], ZIGZAG[3] + np.array([0.1, -0.05, 0.08, 0.0, 0.02, 0.0])
    move = Move(vias, ("approach",) * 3, final_line=goal)
    timed = time_parameterize([move], LIMITS, DT, 0.3, always_free)
    assert limit_violation(timed.q, DT, LIMITS) is None
    assert np.allclose(timed.q[-1], goal, atol=1e-12) and np.abs(timed.q[-1] - timed.q[-2]).max() / DT < 1e-3
    near_start = int(np.argmin(np.linalg.norm(timed.q - vias[-1], axis=1)))
    after = timed.q[near_start + 1 :]
    assert _on_segment(after, vias[-1], goal).all()  # from the line's start on, on it
    assert np.linalg.norm(timed.q[near_start + 1] - timed.q[near_start]) / DT > 0.05  # rad/s: arriving at speed
    assert not _on_segment(timed.q[near_start - 5 : near_start - 1], vias[-1], goal).any()  # coming from elsewhere


def test_a_final_line_whose_entry_at_speed_is_not_free_is_entered_from_rest():
    vias, goal = ZIGZAG[:4], ZIGZAG[3] + np.array([0.1, -0.05, 0.08, 0.0, 0.02, 0.0])

    def on_the_polyline(q: np.ndarray, phase: str) -> np.ndarray:
        """Near the line's start, only the polyline itself and the line are free."""
        near = np.linalg.norm(q - vias[-1], axis=1) < 0.05
        on = np.minimum(_distance_to_segment(q, vias[-2], vias[-1]), _distance_to_segment(q, vias[-1], goal)) < 1e-9
        return ~near | on

    timed = time_parameterize([Move(vias, ("approach",) * 3, final_line=goal)], LIMITS, DT, 0.3, on_the_polyline)
    assert on_the_polyline(timed.q, "approach").all()
    at_start = int(np.argmin(np.linalg.norm(timed.q - vias[-1], axis=1)))
    assert np.linalg.norm(timed.q[at_start] - vias[-1]) < 1e-9  # it stopped there
    assert _on_segment(timed.q[at_start:], vias[-1], goal).all()
