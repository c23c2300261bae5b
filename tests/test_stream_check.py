"""A stream at the joint limits, as the rollout makes them, slowed until the servo loop's limiter sends it unchanged."""

from __future__ import annotations

import numpy as np

from harvestd.config import Config
from harvestd.control.limiter import JointLimiter, JointLimits
from harvestd.servo.stream_check import TRACKING_TOLERANCE_RAD, make_streamable, slowed, tracking_deviation

LIMITS = JointLimits.from_arm_config(Config().arm)
DT = 0.008
HOME = np.radians(Config().arm.home_deg)


def at_the_limits() -> tuple[np.ndarray, tuple[str, ...]]:
    """Joints 1 and 4 driven at full speed one way, then braked and driven back, as a rollout's joint move is."""
    limiter = JointLimiter(LIMITS, DT, HOME.copy())
    wish = np.array(LIMITS.max_velocity) * np.array([1, 0, 0, -1, 0, 0])
    samples = [limiter.q]
    for k in range(200):  # within 50 degrees of home: far from the position limits
        samples.append(limiter.step_velocity(wish if k < 40 else -wish if k < 90 else np.zeros(6)))
    labels = tuple("approach" if k < 100 else "place" for k in range(len(samples)))
    return np.array(samples), labels


def test_the_servo_limiter_strays_from_a_stream_at_the_limits():
    q, labels = at_the_limits()
    assert tracking_deviation(q, labels, DT, LIMITS) > 100 * TRACKING_TOLERANCE_RAD


def test_slowed_down_it_goes_out_unchanged_on_the_same_path_to_the_same_end():
    q, labels = at_the_limits()
    stream = make_streamable(q, labels, DT, LIMITS)
    assert stream is not None and stream.scale < 1.0
    assert stream.deviation_rad <= TRACKING_TOLERANCE_RAD
    assert tracking_deviation(stream.q, stream.phase, DT, LIMITS) <= TRACKING_TOLERANCE_RAD
    assert np.array_equal(stream.q[0], q[0]) and np.array_equal(stream.q[-1], q[-1])
    assert len(stream.q) >= (len(q) - 1) / stream.scale
    # The same path: every new sample lies between two neighbouring old ones, joint by joint.
    index = np.clip(
        np.searchsorted(np.arange(len(q)) * DT, np.arange(len(stream.q)) * DT * stream.scale), 1, len(q) - 1
    )
    low, high = np.minimum(q[index - 1], q[index]), np.maximum(q[index - 1], q[index])
    assert np.all(stream.q >= low - 1e-6) and np.all(stream.q <= high + 1e-6)
    # Phases keep their order and their share of the time.
    assert stream.phase[0] == "approach" and stream.phase[-1] == "place"
    assert abs(stream.phase.count("approach") * stream.scale - labels.count("approach")) <= 2


def test_a_stream_within_the_limits_goes_out_as_it_is():
    q, labels = at_the_limits()
    gentle, gentle_labels = slowed(q, labels, DT, 0.5)
    stream = make_streamable(gentle, gentle_labels, DT, LIMITS)
    assert stream is not None and stream.scale == 1.0
    assert np.array_equal(stream.q, gentle) and stream.phase == gentle_labels
