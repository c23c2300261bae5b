"""The stream check: a plan run through the servo loop's own limiter goes out unchanged, or is slowed until it does.

A sample the limiter cannot reach in one period becomes a braking step, after which the stream is chased
from behind, off the checked path; `docs/servo.md` says how plans keep clear of that.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline

from harvestd.control.limiter import JointLimiter, JointLimits
from harvestd.servo.trajectory import StreamTrajectory

FloatArray = NDArray[np.float64]
TRACKING_TOLERANCE_RAD = 1e-4  # the limiter's output this near every sample: the stream goes out as planned
TIME_SCALES = (1.0, 0.97, 0.94, 0.91, 0.88, 0.85, 0.8, 0.75, 0.7)  # tried in turn, fastest first


@dataclass(frozen=True, eq=False)
class Streamable:
    """The samples to stream (every `dt`), their phases, and the time scale applied (1: as planned)."""

    q: FloatArray
    phase: tuple[str, ...]
    scale: float
    deviation_rad: float  # the largest distance of the limiter's output from the samples


def tracking_deviation(
    q: FloatArray, phase: tuple[str, ...], dt: float, limits: JointLimits, give_up: float = np.inf
) -> float:
    """How far the servo loop's limiter, started at rest on `q[0]`, strays from the samples (rad, any joint);
    it stops at the first sample farther than `give_up`."""
    stream = StreamTrajectory.from_samples(q, phase, dt)
    limiter = JointLimiter(limits, dt, stream.q[0].copy())
    worst = 0.0
    for i in range(len(stream)):
        sent = limiter.step_track(stream.q[i], stream.qd[i], stream.qdd[i])
        worst = max(worst, float(np.max(np.abs(sent - stream.q[i]))))
        if worst > give_up:
            break
    return worst


def slowed(q: FloatArray, phase: tuple[str, ...], dt: float, scale: float) -> tuple[FloatArray, tuple[str, ...]]:
    """The same path in time stretched by 1 / `scale`: resampled every `dt` on the spline through the samples.

    The whole stream is slowed, not only its stretches near the limits (see `docs/servo.md`).
    """
    t = np.arange(len(q)) * dt
    spline = CubicSpline(t, q, axis=0, bc_type="clamped")
    steps = int(np.ceil(t[-1] / (scale * dt) - 1e-9))
    times = np.minimum(np.arange(steps + 1) * scale * dt, t[-1])
    source = np.minimum(np.floor(times / dt + 1e-9).astype(int), len(q) - 1)
    resampled = spline(times)
    resampled[-1] = q[-1]  # exactly where the plan ends (the place pose)
    labels = np.asarray(phase)[source]
    return resampled, tuple(str(label) for label in labels)


def make_streamable(q: FloatArray, phase: tuple[str, ...], dt: float, limits: JointLimits) -> Streamable | None:
    """The plan as the servo loop can send it unchanged (slowed if need be), None when no scale tried allows it."""
    q = np.asarray(q, dtype=float)
    for scale in TIME_SCALES:
        samples, labels = (q, phase) if scale == 1.0 else slowed(q, phase, dt, scale)
        deviation = tracking_deviation(samples, labels, dt, limits, give_up=TRACKING_TOLERANCE_RAD)
        if deviation <= TRACKING_TOLERANCE_RAD:
            return Streamable(samples, labels, scale, deviation)
    return None
