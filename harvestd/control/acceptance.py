"""The one acceptance of a planned pick, shared by the daemon's worker, `harvestd plan` and `harvestd bench`:
what the servo loop would stream for it, or why it would not. No sample may come within
`STREAM_LIMIT_MARGIN_RAD` of a joint limit (the controller stops the arm there), and the servo loop's
limiter must follow the samples exactly (`streamable.make_streamable`, slowed if need be)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from harvestd.control.limiter import JointLimits
from harvestd.control.pick_plan import JointStream, PickPlan
from harvestd.servo.stream_check import TIME_SCALES, Streamable, make_streamable

FloatArray = NDArray[np.float64]
STREAM_LIMIT_MARGIN_RAD = math.radians(0.5)


@dataclass(frozen=True, eq=False)
class StreamSamples:
    """A joint stream as the servo loop sends it (a `pick_plan.JointStream`)."""

    q: FloatArray
    phase: tuple[str, ...]
    dt: float


def near_joint_limit(q: FloatArray, limits: JointLimits, margin: float = STREAM_LIMIT_MARGIN_RAD) -> str | None:
    """Why a joint stream may not go to the controller (a joint within `margin` of a limit), None when it may."""
    lower, upper = np.asarray(limits.lower) + margin, np.asarray(limits.upper) - margin
    beyond = np.maximum(lower - q, q - upper)  # (n, 6), > 0 where a sample is too near a limit
    if not np.any(beyond > 0):
        return None
    sample, joint = np.unravel_index(int(np.argmax(beyond)), beyond.shape)
    return (
        f"the trajectory runs joint {joint + 1} to {math.degrees(float(q[sample, joint])):.1f} deg, within "
        f"{math.degrees(margin):.1f} deg of its limit, where the controller stops the arm"
    )


def stream_for(q: FloatArray, phase: tuple[str, ...], dt: float, limits: JointLimits) -> Streamable | str:
    """The samples the servo loop would send for a trajectory, or why there are none."""
    too_near = near_joint_limit(q, limits)  # first: the limiter would brake there
    if too_near is not None:
        return too_near
    stream = make_streamable(q, phase, dt, limits)
    if stream is None:
        slowest = min(TIME_SCALES)
        return f"the servo stream cannot follow the trajectory within the joint limits, even at {slowest:.0%} speed"
    return near_joint_limit(stream.q, limits) or stream


def accepted_stream(trajectory: JointStream, limits: JointLimits) -> JointStream | str:
    """The trajectory as the servo loop would stream it (itself, or slowed), or why it would not."""
    stream = stream_for(np.asarray(trajectory.q), tuple(trajectory.phase), trajectory.dt, limits)
    if isinstance(stream, str):
        return stream
    return trajectory if stream.scale == 1.0 else StreamSamples(stream.q, stream.phase, trajectory.dt)


def accepted(plan: PickPlan, limits: JointLimits) -> PickPlan:
    """`plan` with the trajectory the servo loop would stream, or refused with the reason the daemon gives."""
    if not plan.ok or plan.trajectory is None:
        return plan
    stream = accepted_stream(plan.trajectory, limits)
    if isinstance(stream, str):
        return dataclasses.replace(plan, ok=False, reason=stream, subspace=None, q_pick=None, nodes=0, trajectory=None)
    return dataclasses.replace(plan, trajectory=stream)
