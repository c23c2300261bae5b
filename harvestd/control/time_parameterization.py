"""Time-parameterization of joint-space via-point paths, for the sampling-based baselines.

A sampling planner returns a polyline in joint space whose straight segments were collision-checked.
To compare cycle times fairly with OPS, the polyline is executed the way a robot controller executes
`moveJoint` with a blend radius, under the same speed, acceleration and jerk limits the servo stream
obeys: ruckig drives the arm time-optimally toward the next via point and, once within the blend
radius of it, already toward the one after, so the arm sweeps around inner via points instead of
stopping at each. Blending leaves the checked segments near the corners, so every sample (and the
straight line between consecutive samples) is checked again; a corner whose blend collides gets a
quarter of its radius, down to an exact stop. Moving from rest to rest with ruckig's phase synchronization
is a straight line in joint space, so with all radii zero the motion lies on the checked polyline.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from ruckig import InputParameter, OutputParameter, Result, Ruckig, Synchronization

from harvestd.control.limiter import JointLimits

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# Called with consecutive samples (n, 6) all of one phase; True where the sample and the straight
# joint-space motion from the previous sample are collision-free.
MotionCheck = Callable[[FloatArray, str], BoolArray]

# Ruckig's one-period solve fails numerically on a stream that runs exactly at the limits, so the
# trajectory is timed at 99 % of them: the servo loop's limiter then passes it through unchanged.
LIMIT_MARGIN = 0.99
_SHRINK = 4.0  # a colliding corner's blend radius is divided by this per repair
_MAX_REPAIRS = 4  # repairs before every corner becomes an exact stop (each re-checks the whole move)
_MIN_BLEND_RAD = 0.01


@dataclass(frozen=True)
class Move:
    """A polyline traversed without stopping at its inner vertices; the arm rests at both ends."""

    waypoints: FloatArray  # (n, 6); the first is where the arm is when the move starts
    phases: tuple[str, ...]  # the label of each of the n - 1 segments

    def __post_init__(self) -> None:
        if self.waypoints.ndim != 2 or self.waypoints.shape[1] != 6 or len(self.waypoints) < 2:
            raise ValueError(f"a move needs at least two 6-joint waypoints, got shape {self.waypoints.shape}")
        if len(self.phases) != len(self.waypoints) - 1:
            raise ValueError(f"{len(self.waypoints) - 1} segments but {len(self.phases)} phase labels")


@dataclass(frozen=True)
class Dwell:
    """The arm holds still (e.g. while the cutter closes)."""

    phase: str
    duration_s: float


@dataclass(frozen=True)
class TimedTrajectory:
    """Joint samples every `dt`, from the start configuration (sample 0) to rest at the end."""

    dt: float
    q: FloatArray  # (T, 6)
    qd: FloatArray  # (T, 6)
    qdd: FloatArray  # (T, 6)
    phase: tuple[str, ...]

    @property
    def duration_s(self) -> float:
        return (len(self.q) - 1) * self.dt


class TrajectoryError(RuntimeError):
    """No collision-free timing was found (the polyline itself collides: a bug upstream)."""


def time_parameterize(
    program: Sequence[Move | Dwell],
    limits: JointLimits,
    dt: float,
    blend_radius: float,
    motion_is_free: MotionCheck,
) -> TimedTrajectory:
    """Sample the whole program at `dt` within `limits`, blending inner via points of each move."""
    first = next((item for item in program if isinstance(item, Move)), None)
    if first is None:
        raise ValueError("a program needs at least one move")
    q0 = first.waypoints[0]
    chunks: list[tuple[FloatArray, FloatArray, FloatArray, list[str]]] = [
        (q0[None, :].copy(), np.zeros((1, 6)), np.zeros((1, 6)), [first.phases[0]])
    ]
    for item in program:
        last_q = chunks[-1][0][-1]
        if isinstance(item, Dwell):
            ticks = round(item.duration_s / dt)
            hold = np.repeat(last_q[None, :], ticks, axis=0)
            chunks.append((hold, np.zeros_like(hold), np.zeros_like(hold), [item.phase] * ticks))
            continue
        if not np.allclose(item.waypoints[0], last_q, atol=1e-9):
            raise ValueError("a move must start where the previous one ended")
        q, qd, qdd, labels = _blend_move(item, limits, dt, blend_radius, motion_is_free)
        q[-1] = item.waypoints[-1]  # ruckig finishes there to rounding; the next move starts exactly there
        chunks.append((q, qd, qdd, labels))
    return TimedTrajectory(
        dt=dt,
        q=np.concatenate([c[0] for c in chunks]),
        qd=np.concatenate([c[1] for c in chunks]),
        qdd=np.concatenate([c[2] for c in chunks]),
        phase=tuple(label for c in chunks for label in c[3]),
    )


def _blend_move(
    move: Move, limits: JointLimits, dt: float, blend_radius: float, motion_is_free: MotionCheck
) -> tuple[FloatArray, FloatArray, FloatArray, list[str]]:
    """The move sampled after the start sample; corner radii shrink where the blend collides."""
    inner = len(move.waypoints) - 2
    radii = np.full(inner, blend_radius)
    for _ in range(_MAX_REPAIRS + 1):
        q, qd, qdd, segment = _track(move.waypoints, radii, limits, dt)
        previous = np.concatenate([move.waypoints[:1], q[:-1]])
        colliding = np.zeros(len(q), dtype=bool)
        for index, label in enumerate(move.phases):
            rows = np.flatnonzero(segment == index)
            if rows.size:
                stretch = np.concatenate([previous[rows[:1]], q[rows]])
                colliding[rows] = ~motion_is_free(stretch, label)[1:]
        outside = (q < np.asarray(limits.lower)) | (q > np.asarray(limits.upper))
        colliding |= outside.any(axis=1)
        if not colliding.any():
            return q, qd, qdd, [move.phases[i] for i in segment]
        if not radii.any():
            raise TrajectoryError("the via-point path itself is not collision-free")
        for index in np.unique(segment[colliding]):
            # Segment `index` runs from via `index` to via `index + 1`; inner via k is waypoint k + 1.
            for corner in (index - 1, index):
                if 0 <= corner < inner:
                    radii[corner] = radii[corner] / _SHRINK if radii[corner] / _SHRINK >= _MIN_BLEND_RAD else 0.0
    radii[:] = 0.0
    q, qd, qdd, segment = _track(move.waypoints, radii, limits, dt)
    return q, qd, qdd, [move.phases[i] for i in segment]


def _track(
    waypoints: FloatArray, radii: FloatArray, limits: JointLimits, dt: float
) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.int64]]:
    """Ruckig toward each via point in turn, switching to the next within its blend radius."""
    otg = Ruckig(6, dt)
    inp = InputParameter(6)
    out = OutputParameter(6)
    inp.max_velocity = [LIMIT_MARGIN * v for v in limits.max_velocity]
    inp.max_acceleration = [LIMIT_MARGIN * a for a in limits.max_acceleration]
    inp.max_jerk = [LIMIT_MARGIN * j for j in limits.max_jerk]
    inp.synchronization = Synchronization.Phase
    inp.current_position = [float(x) for x in waypoints[0]]
    inp.current_velocity = [0.0] * 6
    inp.current_acceleration = [0.0] * 6
    inp.target_velocity = [0.0] * 6
    inp.target_acceleration = [0.0] * 6
    last = len(waypoints) - 1
    target = 1
    inp.target_position = [float(x) for x in waypoints[target]]
    qs: list[list[float]] = []
    qds: list[list[float]] = []
    qdds: list[list[float]] = []
    segment: list[int] = []
    while True:
        result = otg.update(inp, out)
        if result not in (Result.Working, Result.Finished):
            raise TrajectoryError(f"ruckig: {result}")
        qs.append(list(out.new_position))
        qds.append(list(out.new_velocity))
        qdds.append(list(out.new_acceleration))
        segment.append(target - 1)
        out.pass_to_input(inp)
        if target == last and result == Result.Finished:
            break
        if target < last and (
            result == Result.Finished
            or np.linalg.norm(np.asarray(out.new_position) - waypoints[target]) <= radii[target - 1]
        ):
            target += 1
            inp.target_position = [float(x) for x in waypoints[target]]
    return np.array(qs), np.array(qds), np.array(qdds), np.array(segment)


def limit_violation(q: FloatArray, dt: float, limits: JointLimits, tolerance: float = 1e-6) -> str | None:
    """What a sampled trajectory (T, 6) breaks of `limits`, None when nothing.

    Finite differences of samples are averages of the true derivatives over one to three periods, so
    a trajectory within its limits passes; any stream (OPS's rollout or a baseline's) can be checked.
    """
    q = np.asarray(q, dtype=float)
    if np.any(q < np.asarray(limits.lower) - tolerance) or np.any(q > np.asarray(limits.upper) + tolerance):
        return "a joint leaves its position range"
    scale = 1.0 + tolerance
    for order, (name, bound) in enumerate(
        (("speed", limits.max_velocity), ("acceleration", limits.max_acceleration), ("jerk", limits.max_jerk)), 1
    ):
        if len(q) > order:
            derivative = np.diff(q, order, axis=0) / dt**order
            worst = np.max(np.abs(derivative) / np.asarray(bound))
            if worst > scale:
                return f"{name} reaches {worst:.3f} of its limit"
    return None
