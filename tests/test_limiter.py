"""The ruckig limiter: exact pass-through of in-limit streams, limits held whatever the wish."""

import numpy as np
import pytest

from harvestd.config import Config
from harvestd.control.limiter import JointLimiter, JointLimits, LimiterError

DT = 0.008
LIMITS = JointLimits.from_arm_config(Config().arm)
VMAX = np.asarray(LIMITS.max_velocity)
AMAX = np.asarray(LIMITS.max_acceleration)


def assert_within_limits(q: np.ndarray) -> None:
    """Finite differences of a streamed sequence stay within speed, acceleration and position limits."""
    v = np.diff(q, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    assert np.all(np.abs(v) <= VMAX * (1 + 1e-6) + 1e-9)
    assert np.all(np.abs(a) <= AMAX * (1 + 1e-3) + 1e-6)
    assert np.all(q >= np.asarray(LIMITS.lower) - 1e-9) and np.all(q <= np.asarray(LIMITS.upper) + 1e-9)


def test_a_stream_within_the_limits_passes_through_exactly():
    t = np.arange(0.0, 3.0, DT)
    q = np.outer(0.3 * np.sin(2.0 * t), np.ones(6))
    qd = np.outer(0.6 * np.cos(2.0 * t), np.ones(6))
    qdd = np.outer(-1.2 * np.sin(2.0 * t), np.ones(6))
    limiter = JointLimiter(LIMITS, DT, q[0])
    limiter.reset(q[0], qd[0], qdd[0])
    out = np.array([limiter.step_track(q[k], qd[k], qdd[k]) for k in range(1, len(t))])
    assert np.max(np.abs(out - q[1:])) < 1e-9


def test_a_jump_is_spread_out_within_speed_and_acceleration_limits():
    limiter = JointLimiter(LIMITS, DT, np.zeros(6))
    out = np.array([np.zeros(6)] + [limiter.step_track(np.full(6, 1.0)) for _ in range(300)])
    assert_within_limits(out)
    assert np.allclose(out[-1], 1.0)
    assert np.max(np.abs(np.diff(out, axis=0))) > 0.9 * VMAX[0] * DT  # it did move at full speed


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_full_speed_target_already_braking_is_capped_not_refused(sign):
    """ruckig raises on a target at full speed whose braking acceleration implies it was faster just before."""
    limiter = JointLimiter(LIMITS, DT, np.zeros(6))
    limiter.reset(np.zeros(6), sign * VMAX * 0.99, np.zeros(6))
    q = limiter.q
    out = [q]
    for _ in range(50):
        q = q + sign * VMAX * DT
        out.append(limiter.step_track(q, sign * VMAX, -sign * AMAX))
    assert_within_limits(np.array(out))


@pytest.mark.parametrize("start_deg", [0.0, 120.0, 170.0, 174.9])
def test_velocity_wishes_never_take_a_joint_past_its_range(start_deg):
    limiter = JointLimiter(LIMITS, DT, np.radians([start_deg, 0, 0, 0, 0, 0]))
    out = [limiter.q] + [limiter.step_velocity(np.array([10.0, 0, 0, 0, 0, -10.0])) for _ in range(600)]
    assert_within_limits(np.array(out))
    assert limiter.qd[0] == pytest.approx(0.0, abs=1e-9)


def test_random_wishes_keep_every_step_within_the_limits():
    rng = np.random.default_rng(3)
    limiter = JointLimiter(LIMITS, DT, np.zeros(6))
    out = [limiter.q]
    for _ in range(1500):
        kind = rng.integers(3)
        if kind == 0:
            out.append(limiter.step_velocity(rng.uniform(-5, 5, 6)))
        elif kind == 1:
            out.append(limiter.step_track(rng.uniform(-3.5, 3.5, 6), rng.uniform(-4, 4, 6), rng.uniform(-20, 20, 6)))
        else:
            out.append(limiter.step_stop())
    assert_within_limits(np.array(out))


def test_stop_brakes_to_rest():
    limiter = JointLimiter(LIMITS, DT, np.zeros(6))
    for _ in range(100):
        limiter.step_velocity(np.full(6, 1.5))
    for _ in range(200):
        limiter.step_stop()
    assert limiter.at_rest


def test_a_move_toward_a_goal_from_rest_keeps_to_the_straight_line_and_arrives_at_rest():
    """The rollout's free-space transfers: OPS checked the straight joint-space segment free, so the move
    must keep to it (phase synchronisation) and end exactly there, at rest."""
    start = np.array([1.0, 0.4, 2.2, -1.5, 1.3, 0.0])
    goal = np.array([1.7, 1.2, 2.5, -2.4, 2.0, 0.3])
    limiter = JointLimiter(LIMITS, DT, start)
    q = [start]
    for _ in range(1000):
        if limiter.at_rest and np.array_equal(limiter.q, goal):
            break
        q.append(limiter.step_toward(goal))
    path = np.array(q)
    assert np.allclose(path[-1], goal, atol=1e-9) and limiter.at_rest
    share = (path - start) @ (goal - start) / float((goal - start) @ (goal - start))
    off_line = path - start - np.outer(share, goal - start)
    assert np.max(np.abs(off_line)) < 1e-6 and np.all(np.diff(share) >= -1e-12)
    assert_within_limits(path)


def test_a_move_toward_a_goal_keeps_to_the_line_when_the_joints_limit_ratios_differ():
    """Joints whose speed, acceleration and jerk limits stand in different ratios cannot share one profile
    shape under ruckig's phase synchronisation alone; the move must still keep to the line."""
    start = np.zeros(6)
    goal = np.array([0.0, 1.33, 0.0, 0.0, -1.44, -0.79])
    limiter = JointLimiter(LIMITS, DT, start)
    q = [start]
    for _ in range(2000):
        if limiter.at_rest and np.array_equal(limiter.q, goal):
            break
        q.append(limiter.step_toward(goal))
    path = np.array(q)
    assert np.allclose(path[-1], goal, atol=1e-9) and limiter.at_rest
    share = path @ goal / float(goal @ goal)
    assert np.max(np.abs(path - np.outer(share, goal))) < 1e-6
    assert_within_limits(path)


def test_a_move_toward_a_goal_starts_from_the_current_motion():
    """Moving at speed when the goal is set: the move brakes within the limits instead of jumping."""
    limiter = JointLimiter(LIMITS, DT, np.zeros(6))
    q = [limiter.q]
    for _ in range(60):
        q.append(limiter.step_velocity(np.full(6, 1.5)))
    for _ in range(1000):
        if limiter.at_rest:
            break
        q.append(limiter.step_toward(np.zeros(6)))
    assert limiter.at_rest and np.allclose(limiter.q, 0.0, atol=1e-9)
    assert_within_limits(np.array(q))


def test_non_finite_commands_are_refused():
    limiter = JointLimiter(LIMITS, DT, np.zeros(6))
    with pytest.raises(LimiterError, match="finite"):
        limiter.step_velocity(np.array([0, 0, np.nan, 0, 0, 0]))
    with pytest.raises(LimiterError, match="finite"):
        limiter.step_track(np.array([0, 0, 0, np.inf, 0, 0]))
    with pytest.raises(LimiterError, match="finite"):
        limiter.step_toward(np.array([0, np.nan, 0, 0, 0, 0]))
    with pytest.raises(LimiterError):
        limiter.step_track(np.zeros(5))
