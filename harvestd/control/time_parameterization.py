"""Time-parameterization of joint-space via-point paths, for the sampling-based baselines and OPS's re-timing.

A sampling planner returns a polyline in joint space whose straight segments were collision-checked.
To compare cycle times fairly with OPS, the polyline is executed the way a robot controller executes
`moveJoint` with a blend radius, under the same speed, acceleration and jerk limits the servo stream
obeys: ruckig drives the arm time-optimally toward the next via point and, once within the blend
radius of it, already toward the one after, so the arm sweeps around inner via points instead of
stopping at each. Blending leaves the checked segments near the corners, so every sample is checked
again; a segment that collides gives the corner it starts at a quarter of its radius (down to an exact
stop) and only that stretch is sampled again. Moving from rest to rest with ruckig's phase
synchronization is a straight line in joint space, so from an exact stop the motion lies on the checked
polyline.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from ruckig import InputParameter, OutputParameter, Result, Ruckig, Synchronization, Trajectory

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
_MIN_BLEND_RAD = 0.01
_AT_REST = 1e-9  # rad/s, rad/s^2: ruckig's arrival, to rounding
# A final line is entered at these shares of its entry speed (0: from rest at its start), the quickest free.
_ENTRY_SHARES = (1.0, 0.5, 0.25, 0.0)


@dataclass(frozen=True)
class Move:
    """A polyline traversed without stopping at its inner vertices; the arm rests at both ends."""

    waypoints: FloatArray  # (n, 6); the first is where the arm is when the move starts
    phases: tuple[str, ...]  # the label of each of the n - 1 segments
    radii: FloatArray | None = None  # (n - 2,) rad: each inner via's blend radius; None: the program's
    # (6,): after the last waypoint the arm goes on straight to here and rests, entering this line at speed
    # along it rather than blending into it (the last stretch of an approach); labelled like the last segment.
    final_line: FloatArray | None = None

    def __post_init__(self) -> None:
        if self.waypoints.ndim != 2 or self.waypoints.shape[1] != 6 or len(self.waypoints) < 2:
            raise ValueError(f"a move needs at least two 6-joint waypoints, got shape {self.waypoints.shape}")
        if len(self.phases) != len(self.waypoints) - 1:
            raise ValueError(f"{len(self.waypoints) - 1} segments but {len(self.phases)} phase labels")
        if self.radii is not None and np.shape(self.radii) != (len(self.waypoints) - 2,):
            raise ValueError(f"{len(self.waypoints) - 2} inner via points but radii of shape {np.shape(self.radii)}")
        if self.final_line is not None and np.shape(self.final_line) != (6,):
            raise ValueError(f"a final line ends at 6 joints, got shape {np.shape(self.final_line)}")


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
    """Sample the whole program at `dt` within `limits`, blending inner via points of each move (within
    `blend_radius`, or the move's own radii)."""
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
        # ruckig finishes there to rounding; the next move starts exactly there
        q[-1] = item.waypoints[-1] if item.final_line is None else item.final_line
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
    """The move sampled after the start sample, each corner blended within its radius as far as that is free.

    Segment k (toward waypoint k + 1) is sampled from the state in which the arm entered it, so only the
    blend of the corner it starts at (and of the corners before, through that state) can make it collide:
    a colliding segment shrinks the radius of its own start corner and is sampled again, with the previous
    segment run on to the new switching point (and checked again, backing up further if that collides).
    A corner at radius zero is an exact stop, from which the segment runs straight along the checked
    polyline: the repairs end, each touching only the corners that need it.
    """
    waypoints = move.waypoints
    radii = np.full(len(waypoints) - 2, blend_radius) if move.radii is None else np.array(move.radii, dtype=float)
    tracker = _Tracker(limits, dt)
    final = None if move.final_line is None else _FinalLine(waypoints[-1], move.final_line, limits)
    lower, upper = np.asarray(limits.lower), np.asarray(limits.upper)
    rest = (waypoints[0].copy(), np.zeros(6), np.zeros(6))
    # segments[k]: the samples (q, qd, qdd) of segment k, after the state it starts from.
    segments: list[tuple[FloatArray, FloatArray, FloatArray]] = []
    k = 0
    while k < len(waypoints) - 1:
        start = rest if k == 0 else tuple(part[-1] for part in segments[k - 1])
        last = k + 1 == len(waypoints) - 1
        if last and final is not None:
            samples, free = _onto_final_line(tracker, start, final, move.phases[k], motion_is_free)
        else:
            samples = tracker.run(start, waypoints[k + 1], 0.0 if last else radii[k])
            stretch = np.concatenate([start[0][None, :], samples[0]])
            free = motion_is_free(stretch, move.phases[k])[1:]
        free &= np.all((samples[0] >= lower) & (samples[0] <= upper), axis=1)
        if free.all():
            del segments[k:]
            segments.append(samples)
            k += 1
            continue
        # The corner this segment starts at blends too widely (or, at radius zero, the polyline collides).
        if k == 0 or radii[k - 1] == 0.0:
            raise TrajectoryError("the via-point path itself is not collision-free")
        shrunk = radii[k - 1] / _SHRINK
        radii[k - 1] = shrunk if shrunk >= _MIN_BLEND_RAD else 0.0
        k -= 1  # the previous segment runs on to the new switching point, and is checked again
    q = np.concatenate([s[0] for s in segments])
    qd = np.concatenate([s[1] for s in segments])
    qdd = np.concatenate([s[2] for s in segments])
    labels = [label for label, s in zip(move.phases, segments, strict=True) for _ in range(len(s[0]))]
    return q, qd, qdd, labels


def _onto_final_line(
    tracker: _Tracker,
    start: tuple[FloatArray, FloatArray, FloatArray],
    final: _FinalLine,
    phase: str,
    motion_is_free: MotionCheck,
) -> tuple[tuple[FloatArray, FloatArray, FloatArray], BoolArray]:
    """The last segment onto the final line and along it: the quickest free one of entering the line at its
    entry speed, at fractions of it, or from rest at its start; else the quickest of all (not free)."""
    best: tuple[tuple[FloatArray, FloatArray, FloatArray], BoolArray] | None = None
    for share in _ENTRY_SHARES:
        speed = share * final.entry_speed
        if speed > 0.0:
            onto, lead = tracker.run_onto(start, final.start, speed * final.chord)
        else:
            onto, lead = tracker.run(start, final.start, 0.0), 0.0
        samples = _concatenate(onto, final.sampled(speed, lead, tracker.dt, first=speed > 0.0))
        free = motion_is_free(np.concatenate([start[0][None, :], samples[0]]), phase)[1:]
        if best is None or (free.all(), -len(samples[0])) > (best[1].all(), -len(best[0][0])):
            best = (samples, free)
    assert best is not None
    return best


class _FinalLine:
    """A straight joint-space segment followed exactly: a jerk-limited profile along it at the limits of the
    joint that limits it (as from rest, `_Tracker._run_line`), entered at the fastest speed from which it
    can brake to rest within `_BRAKING_ROOM` of its length."""

    _BRAKING_ROOM = 0.9

    def __init__(self, start: FloatArray, goal: FloatArray, limits: JointLimits) -> None:
        self.start = np.asarray(start, dtype=float)
        self.chord = np.asarray(goal, dtype=float) - self.start  # dq per unit of the line's parameter
        moving = np.abs(self.chord) > 1e-12
        self.v, self.a, self.j = (
            LIMIT_MARGIN * float(np.min(np.asarray(bound)[moving] / np.abs(self.chord[moving])))
            if moving.any()
            else 1e9
            for bound in (limits.max_velocity, limits.max_acceleration, limits.max_jerk)
        )
        lo, hi = 0.0, self.v
        for _ in range(50):  # bisection: the braking distance grows with the speed
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self._braking_distance(mid) <= self._BRAKING_ROOM else (lo, mid)
        self.entry_speed = lo

    def _braking_distance(self, speed: float) -> float:
        """From `speed` at zero acceleration to rest, jerk-limited."""
        if speed >= self.a * self.a / self.j:
            return 0.5 * speed * (speed / self.a + self.a / self.j)
        return speed * math.sqrt(speed / self.j)

    def sampled(self, speed: float, lead: float, dt: float, first: bool) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Samples (q, qd, qdd) along the line entered at `speed`, at `lead` + k dt after its start (from k = 0
        when `first`, else from k = 1: the sample at its start is already there), to rest at its end."""
        inp = InputParameter(1)
        inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [speed], [0.0]
        inp.target_position, inp.target_velocity, inp.target_acceleration = [1.0], [0.0], [0.0]
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [self.v], [self.a], [self.j]
        profile = Trajectory(1)
        if Ruckig(1).calculate(inp, profile) not in (Result.Working, Result.Finished):
            raise TrajectoryError("ruckig cannot time the final line")
        times = np.arange(lead if first else lead + dt, profile.duration + dt, dt)
        state = np.array([[p[0] for p in profile.at_time(float(min(t, profile.duration)))] for t in times])
        state[-1] = (1.0, 0.0, 0.0)  # the last sample is the end, at rest
        return self.start + state[:, :1] * self.chord, state[:, 1:2] * self.chord, state[:, 2:3] * self.chord


def _concatenate(*parts: tuple[FloatArray, FloatArray, FloatArray]) -> tuple[FloatArray, FloatArray, FloatArray]:
    q, qd, qdd = (np.concatenate([p[i] for p in parts]) for i in range(3))
    return q, qd, qdd


class _Tracker:
    """Ruckig at the servo period toward one via point from a given state, at the limits less the margin.

    From rest the motion is a one-dimensional profile along the straight segment, at the limits of the
    joint that limits it: ruckig's phase synchronization falls back to time synchronization (off the
    segment, by milliradians) when some joint moves next to nothing.
    """

    def __init__(self, limits: JointLimits, dt: float) -> None:
        self._max = tuple(
            LIMIT_MARGIN * np.asarray(bound)
            for bound in (limits.max_velocity, limits.max_acceleration, limits.max_jerk)
        )
        self.dt = dt
        self._otg = Ruckig(6, dt)
        self._inp = InputParameter(6)
        self._out = OutputParameter(6)
        self._inp.max_velocity, self._inp.max_acceleration, self._inp.max_jerk = (
            [float(x) for x in m] for m in self._max
        )
        self._inp.synchronization = Synchronization.Phase
        self._inp.target_velocity = [0.0] * 6
        self._inp.target_acceleration = [0.0] * 6
        self._line_otg = Ruckig(1, dt)
        self._line_inp = InputParameter(1)
        self._line_out = OutputParameter(1)
        self._line_inp.current_position = [0.0]
        self._line_inp.target_position = [1.0]
        self._line_inp.target_velocity = [0.0]
        self._line_inp.target_acceleration = [0.0]

    def run(
        self, start: tuple[FloatArray, FloatArray, FloatArray], target: FloatArray, radius: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Samples (q, qd, qdd) from `start` toward `target` (to rest there), up to the first within `radius`
        of it (where the next segment takes over) or the arrival."""
        if np.max(np.abs(start[1])) < _AT_REST and np.max(np.abs(start[2])) < _AT_REST:
            return self._run_line(start[0], target, radius)
        inp, out = self._inp, self._out
        inp.current_position, inp.current_velocity, inp.current_acceleration = ([float(x) for x in v] for v in start)
        inp.target_position = [float(x) for x in target]
        self._otg.reset()
        qs: list[list[float]] = []
        qds: list[list[float]] = []
        qdds: list[list[float]] = []
        while True:
            result = self._otg.update(inp, out)
            if result not in (Result.Working, Result.Finished):
                raise TrajectoryError(f"ruckig: {result}")
            qs.append(list(out.new_position))
            qds.append(list(out.new_velocity))
            qdds.append(list(out.new_acceleration))
            out.pass_to_input(inp)
            if result == Result.Finished or np.linalg.norm(np.asarray(out.new_position) - target) <= radius:
                return np.array(qs), np.array(qds), np.array(qdds)

    def run_onto(
        self, start: tuple[FloatArray, FloatArray, FloatArray], target: FloatArray, velocity: FloatArray
    ) -> tuple[tuple[FloatArray, FloatArray, FloatArray], float]:
        """Samples from `start` to `target`, arriving with `velocity` (time-synchronised), before the arrival;
        and how long after the arrival the next sample is due (s, in [0, dt))."""
        inp, out = self._inp, self._out
        inp.current_position, inp.current_velocity, inp.current_acceleration = ([float(x) for x in v] for v in start)
        inp.target_position = [float(x) for x in target]
        inp.target_velocity = [float(x) for x in velocity]
        inp.synchronization = Synchronization.Time
        self._otg.reset()
        qs: list[list[float]] = []
        qds: list[list[float]] = []
        qdds: list[list[float]] = []
        try:
            while True:
                result = self._otg.update(inp, out)
                if result == Result.Finished:
                    lead = out.time - out.trajectory.duration
                    return (
                        np.array(qs).reshape(-1, 6),
                        np.array(qds).reshape(-1, 6),
                        np.array(qdds).reshape(-1, 6),
                    ), lead
                if result != Result.Working:
                    raise TrajectoryError(f"ruckig: {result}")
                qs.append(list(out.new_position))
                qds.append(list(out.new_velocity))
                qdds.append(list(out.new_acceleration))
                out.pass_to_input(inp)
        finally:
            inp.target_velocity = [0.0] * 6
            inp.synchronization = Synchronization.Phase

    def _run_line(self, q0: FloatArray, target: FloatArray, radius: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        chord = target - q0
        longest = float(np.max(np.abs(chord)))
        if longest < _AT_REST:
            return target[None, :].copy(), np.zeros((1, 6)), np.zeros((1, 6))
        moving = np.abs(chord) > 1e-6 * longest  # the others move next to nothing and limit nothing
        inp, out = self._line_inp, self._line_out
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = (
            [float(np.min(m[moving] / np.abs(chord[moving])))] for m in self._max
        )
        inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
        self._line_otg.reset()
        s: list[tuple[float, float, float]] = []
        length = float(np.linalg.norm(chord))
        while True:
            result = self._line_otg.update(inp, out)
            if result not in (Result.Working, Result.Finished):
                raise TrajectoryError(f"ruckig: {result}")
            s.append((out.new_position[0], out.new_velocity[0], out.new_acceleration[0]))
            out.pass_to_input(inp)
            if result == Result.Finished or (1.0 - out.new_position[0]) * length <= radius:
                profile = np.array(s)
                return q0 + profile[:, :1] * chord, profile[:, 1:2] * chord, profile[:, 2:3] * chord


def rest_to_rest(start: FloatArray, goal: FloatArray, limits: JointLimits, dt: float) -> FloatArray:
    """The samples (n, 6) after `start` of the motion from rest at `start` to rest at `goal` as
    `time_parameterize` times it (a straight segment): a polyline whose segments pass at these samples
    too can always be timed, with exact stops where blends are not free."""
    return _Tracker(limits, dt).run((start, np.zeros(6), np.zeros(6)), goal, 0.0)[0]


def minimum_duration(start: FloatArray, goal: FloatArray, limits: JointLimits) -> float:
    """The shortest time any motion within `limits` takes from rest at `start` to rest at `goal` (s).

    Each joint must itself go from rest to rest within its limits, so no motion, along any path, is
    shorter than the slowest joint's time-optimal profile (ruckig's, the joints unsynchronised): a floor
    for any planner between two stops.
    """
    inp = InputParameter(6)
    inp.current_position = [float(x) for x in start]
    inp.target_position = [float(x) for x in goal]
    inp.current_velocity = inp.current_acceleration = inp.target_velocity = inp.target_acceleration = [0.0] * 6
    inp.max_velocity = list(limits.max_velocity)
    inp.max_acceleration = list(limits.max_acceleration)
    inp.max_jerk = list(limits.max_jerk)
    inp.synchronization = Synchronization.No
    trajectory = Trajectory(6)
    result = Ruckig(6).calculate(inp, trajectory)
    if result not in (Result.Working, Result.Finished):
        raise TrajectoryError(f"ruckig cannot time a rest-to-rest motion ({result})")
    return float(trajectory.duration)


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
