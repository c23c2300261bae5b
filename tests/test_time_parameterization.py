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
