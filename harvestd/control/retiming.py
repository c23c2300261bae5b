"""The controller's path, re-timed at the joint limits.

The task-priority controller finds a good path (around the stems, onto the approach line, with the
yaw aligned) but walks it slowly: its sigmoid gains and its convergence onto each waypoint spend
most of the pick creeping. The path is kept and its timing replaced by the one the baselines get
(`time_parameterization`): each stretch between the samples it is told to rest at (the pick, the
place pose, perhaps the lift) becomes a joint-space polyline and ruckig runs it at the speed,
acceleration and jerk limits, blending through the inner vertices within
`controller.retime_blend_radius` (`retime_joint_blend_radius` in the joint-space moves; shrunk, corner
by corner, where the blend is not free). The polyline:

- keeps every controller sample within `controller.retime_path_tolerance` (Ramer-Douglas-Peucker),
  with a vertex at each change of phase and where a joint-space move meets a Cartesian one;
- is split further (at the sample farthest from it) wherever a segment is not free, so that it is
  free itself and the exact stops the repairs fall back on are too;
- in the joint-space moves (to the entry, from the exit to the place pose: where the controller
  follows OPS's free-space vias one joint group after another) drops every vertex it can go
  straight past, freely: the Cartesian moves (onto the pick, the lift, the way out) keep their shape.

Free means what it meant for the controller's walk, for every sample (of the polyline, densely, and
of the timed motion, every tick): the arm, and the held truss from the first retract sample on, keep
`controller.retime_clearance` from the modelled stems or, where the controller came nearer in that
phase, as near as it came; and outside the camera's crop box, where the model knows nothing, every
capsule stays in front of the row (`planner.row_front_y`, as OPS's free-space moves do; or no further
behind it than the controller went in that phase). The cut dwell stays at the pick configuration.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from numpy.typing import NDArray

from harvestd.control.collision import RobotCapsules, StemObstacles
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimits
from harvestd.control.ops_types import Phase
from harvestd.control.time_parameterization import (
    Dwell,
    Move,
    TimedTrajectory,
    TrajectoryError,
    rest_to_rest,
    time_parameterize,
)
from harvestd.vision.point_cloud import CropBox

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
ChordCheck = Callable[[FloatArray, FloatArray, str], bool]

_HOLDING = (Phase.RETRACT.value, Phase.PLACE.value)
_CHORD_STEP = 0.005  # rad: a polyline segment is checked at samples at most this far apart (any joint)
# m: the steps between the controller's samples within this of a floor are checked too (where its margins
# have kinks, minima over capsules and stems, they dip between two 8 ms samples by a millimetre or two).
_STEP_DIP = 0.003
_ROUNDING = 1e-9  # m: the same configuration's margins, computed in another batch, may differ by rounding
# When no timing passes (an exact stop's motion dipping between two of the controller's samples): the
# blend radius over `_TIGHTEN` with `_ATTEMPTS` path tolerances, each `_TIGHTEN` times finer.
_ATTEMPTS = 3
_TIGHTEN = 2.0
_FINAL_STEP = 0.002  # m: the final approach's line is followed by IK this finely back from the pick ...
_FINAL_BRANCH_STEP = 0.05  # rad: ... no joint moving more than this from one step to the next (else another branch)


@dataclass(frozen=True)
class RowFront:
    """The row's front line (`planner.row_front_y`) and the camera's crop box around the pick point, inside
    which the stem model holds: outside it a capsule must stay in front of (above) the line."""

    y: float
    crop: CropBox
    floor_z: float  # the floor below the arm, which stems and capsules alike keep clear of


@dataclass(frozen=True)
class _Margins:
    """Per configuration: the smallest clearance to the modelled stems, and how far every capsule end stays
    from where the stem model does not hold and the row begins (the larger of its distance in front of the
    row front and its depth inside the crop box; negative: behind the row, outside the box)."""

    stems: FloatArray
    row: FloatArray


class _Surroundings:
    """The free-space test of the re-timed path: stems and the row's front, each with a floor per phase."""

    def __init__(
        self,
        stems: StemObstacles,
        row_front: RowFront | None,
        kinematics: ArmKinematics,
        capsules: RobotCapsules,
        limits: JointLimits,
        dt: float,
    ) -> None:
        self.stems = stems
        self.limits = limits
        self.dt = dt
        self.row_front = row_front
        self.kinematics = kinematics
        self.capsules = capsules
        self.floor: dict[str, tuple[float, float]] = {}  # label -> (stem clearance, row margin) to keep

    def margins(self, q: FloatArray, holding_truss: bool, exact_below: float = np.inf) -> _Margins:
        frames = self.kinematics.frame_poses_batch(q)
        if len(self.stems):
            per_capsule = self.capsules.clearances(frames, self.stems, holding_truss, exact_below)
            stems = per_capsule.min(axis=-1)
        else:
            stems = np.full(len(q), np.inf)
        if self.row_front is not None:  # the floor counts as a stem does
            floor = self.capsules.floor_clearances(frames, holding_truss, self.row_front.floor_z).min(axis=-1)
            stems = np.minimum(stems, floor)
        row = np.full(len(q), np.inf)
        if self.row_front is not None:
            a, b = self.capsules.segments(frames, holding_truss)
            radii = self.capsules.radii(holding_truss)
            ends = np.concatenate((a, b), axis=1)  # (n, 2M, 3)
            lo, hi = self.row_front.crop.lo[:2], self.row_front.crop.hi[:2]
            # Continuous in q (a test of "inside the box" is not, and slivers slip between samples checked).
            inside = np.min(np.minimum(ends[..., :2] - lo, hi - ends[..., :2]), axis=-1)
            front = ends[..., 1] - np.concatenate((radii, radii)) - self.row_front.y
            row = np.maximum(inside, front).min(axis=-1)
        return _Margins(stems, row)

    def keep(self, label: str, walked: FloatArray, keep_clearance: float) -> None:
        """The floors of a phase whose samples are `walked` (n, 6): `keep_clearance` or as near as the
        controller came; in front of the row or as far behind it as the controller went. The controller
        passes the straight steps between its samples too (as checked here: `chord_points`), so where it
        came near a floor they count as well, and the steps of its own path are free."""
        holding = label in _HOLDING
        at = self.margins(walked, holding, exact_below=keep_clearance)
        stem_floor, row_floor = min(keep_clearance, float(at.stems.min())), min(0.0, float(at.row.min()))
        near = (at.stems < stem_floor + _STEP_DIP) | (at.row < row_floor + _STEP_DIP)
        steps = np.flatnonzero(near[:-1] | near[1:])
        if steps.size:
            between = np.concatenate([self.chord_points(walked[i], walked[i + 1]) for i in steps])
            on = self.margins(between, holding, exact_below=keep_clearance)
            stem_floor, row_floor = min(stem_floor, float(on.stems.min())), min(row_floor, float(on.row.min()))
        self.floor[label] = (stem_floor - _ROUNDING, row_floor - _ROUNDING)

    def free(self, q: FloatArray, label: str) -> BoolArray:
        stem_floor, row_floor = self.floor[label]
        margins = self.margins(q, label in _HOLDING, exact_below=stem_floor)
        return (margins.stems >= stem_floor) & (margins.row >= row_floor)

    def chord_points(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """The configurations a segment a-b is checked at: densely, and at the samples of an exact stop's
        motion along it (the margins have kinks, where a minimum between the dense samples can hide)."""
        count = max(2, math.ceil(float(np.max(np.abs(b - a))) / _CHORD_STEP) + 1)
        dense = a + np.linspace(0.0, 1.0, count)[:, None] * (b - a)
        return np.concatenate([dense, rest_to_rest(a, b, self.limits, self.dt)])

    def chord_is_free(self, a: FloatArray, b: FloatArray, label: str) -> bool:
        return bool(self.free(self.chord_points(a, b), label).all())


def retime(
    q: FloatArray,
    phase: Sequence[str],
    joint_space: Sequence[bool],
    stops: Sequence[int],
    limits: JointLimits,
    dt: float,
    cut_dwell_s: float,
    path_tolerance: float,
    blend_radius: float,
    joint_blend_radius: float,
    keep_clearance: float,
    stems: StemObstacles,
    row_front: RowFront | None,
    kinematics: ArmKinematics,
    capsules: RobotCapsules,
    final_approach: float = 0.0,
) -> TimedTrajectory:
    """The path of the samples `q` (N, 6) re-timed, resting at the sample indices `stops` (the last included).

    `joint_space` flags the samples of the controller's joint-space moves (toward a waypoint given in
    joints), whose vertices may be gone straight past and are blended within `joint_blend_radius`
    (`blend_radius` elsewhere: the Cartesian moves keep nearer their lines). The cut samples (the
    controller braking at the pick pose) become a dwell of `cut_dwell_s` at the last of them. Raises
    `TrajectoryError` when no timing keeps clear of the stems.
    """
    labels = np.asarray(phase)
    cut = np.flatnonzero(labels == Phase.CUT.value)
    if not cut.size:
        raise ValueError("the path has no cut")
    # The pick is passed on the way to where the braking ends (a fraction of a millimetre on).
    ends = sorted({*(int(s) for s in stops if s < cut[0] - 1 or s > cut[-1]), int(cut[-1]), len(q) - 1})
    # Cutting the controller's corners must not bring the arm nearer the stems (or further behind the row
    # front) than the controller came in that phase, or than `keep_clearance` where it stayed farther.
    surroundings = _Surroundings(stems, row_front, kinematics, capsules, limits, dt)
    labels_for_check = np.where(labels == Phase.CUT.value, Phase.APPROACH.value, labels)
    for label in np.unique(labels_for_check):
        rows = np.flatnonzero(labels_for_check == label)
        # A phase's segments leave from the sample before its first (the previous phase's last).
        surroundings.keep(str(label), q[max(int(rows[0]) - 1, 0) : int(rows[-1]) + 1], keep_clearance)
    shortcuts = np.asarray(joint_space, dtype=bool)
    final = _final_approach(q, cut, final_approach, kinematics, surroundings) if final_approach > 0.0 else None

    attempts = [(1.0, path_tolerance)]
    attempts += [(1.0 / _TIGHTEN, path_tolerance / _TIGHTEN**k) for k in range(_ATTEMPTS)]
    for share, tolerance in attempts:
        program: list[Move | Dwell] = []
        start = 0
        for end in ends:
            if end > start:
                stretch_q, stretch_labels = q[start : end + 1], labels_for_check[start : end + 1]
                stretch_shortcuts, final_line = shortcuts[start : end + 1], None
                if final is not None and end == cut[-1] and start < final.index:
                    # Up to where the final approach starts, then along it exactly.
                    cut_at = final.index - start
                    stretch_q = np.concatenate([stretch_q[:cut_at], final.start[None, :]])
                    stretch_labels, stretch_shortcuts = stretch_labels[: cut_at + 1], stretch_shortcuts[: cut_at + 1]
                    final_line = q[int(cut[-1])]
                vertices, joint_corners = _polyline(
                    stretch_q, stretch_labels, stretch_shortcuts, tolerance, surroundings.chord_is_free
                )
                radii = share * np.where(joint_corners, joint_blend_radius, blend_radius)
                segment_labels = tuple(str(stretch_labels[b + 1]) for b in vertices[:-1])
                program.append(Move(stretch_q[vertices].copy(), segment_labels, radii, final_line))
            if end == cut[-1]:
                program.append(Dwell(Phase.CUT.value, cut_dwell_s))
            start = end
        try:
            return time_parameterize(program, limits, dt, blend_radius, surroundings.free)
        except TrajectoryError:
            continue
    raise TrajectoryError(f"no re-timed path down to {tolerance:g} rad keeps clear of the stems")


@dataclass(frozen=True)
class _FinalApproach:
    """The last stretch onto the pick: straight (in joint space) from `start`, the configuration
    `final_approach` back from the pick pose along its approach axis, to the pick configuration; it takes
    over from the controller's sample `index`."""

    index: int
    start: FloatArray  # (6,)


def _final_approach(
    q: FloatArray, cut: NDArray[np.int64], distance: float, kinematics: ArmKinematics, surroundings: _Surroundings
) -> _FinalApproach | None:
    """The longest straight final approach of at most `distance` (down to a fifth of it) onto the
    configuration where the cut happens that is free and on that configuration's branch; None when there
    is none (the approach is then re-timed like the rest).

    The controller converges onto the pick pose off the approach axis in its last centimetres, and a
    blend would cut them further, where the open gripper has to slide straight onto the peduncle; a
    straight joint-space line between ends on the axis keeps the TCP near it, and a shorter one nearer.
    """
    q_cut = q[int(cut[-1])]
    pose = kinematics.fk(q_cut)
    axis = pose[:3, 2]
    tcp = np.array([kinematics.fk(sample)[:3, 3] for sample in q[: int(cut[0]) + 1]])
    steps = math.ceil(distance / _FINAL_STEP)
    step = distance / steps
    on_axis = [q_cut]  # every `step` back along the axis, on the pick configuration's branch
    for k in range(1, steps + 1):
        T = pose.copy()
        T[:3, 3] -= k * step * axis
        solutions = kinematics.ik(T, on_axis[-1])
        if not len(solutions) or float(np.max(np.abs(solutions[0] - on_axis[-1]))) > _FINAL_BRANCH_STEP:
            break  # the line leaves the branch here
        on_axis.append(solutions[0])
    label = Phase.APPROACH.value
    for count in range(len(on_axis) - 1, max(1, len(on_axis) // 5) - 1, -1):
        far = np.flatnonzero(np.linalg.norm(tcp - pose[:3, 3], axis=1) >= count * step)
        if not far.size or far[-1] < 1:
            continue
        index, start = int(far[-1]), on_axis[count]
        if surroundings.chord_is_free(start, q_cut, label) and surroundings.chord_is_free(q[index - 1], start, label):
            return _FinalApproach(index, start)
    return None


def _polyline(
    q: FloatArray,
    labels: NDArray[np.str_],
    joint_space: BoolArray,
    tolerance: float,
    chord_is_free: ChordCheck,
) -> tuple[list[int], BoolArray]:
    """The free polyline through samples of `q` (see the module's docstring), a vertex at each change of phase
    and of the kind of move.

    Returns the vertices (indices into `q`) and, per inner vertex, whether both its segments are
    joint-space moves. A segment takes the label of the samples it replaces (their phase after its start
    vertex).
    """
    changes = np.flatnonzero((labels[1:] != labels[:-1]) | (joint_space[1:] != joint_space[:-1])) + 1
    # A sample labelled with the phase (and the kind of move) it belongs to: the vertex where one starts is
    # its last sample before (the entry, the exit: where the Cartesian moves begin and end).
    bounds = [0, *(int(c) - 1 for c in changes if c - 1 > 0), len(q) - 1]
    vertices: set[int] = {0}
    for lo, hi in pairwise(bounds):
        if hi > lo:
            vertices.update(lo + i for i in _simplify(q[lo : hi + 1], tolerance)[1:])
    ordered = _split_until_free(q, labels, sorted(vertices), chord_is_free)
    ordered = _shortcut(q, labels, joint_space, ordered, chord_is_free)
    inner = np.asarray(ordered[1:-1], dtype=int)
    return ordered, joint_space[inner] & joint_space[inner + 1]


def _split_until_free(
    q: FloatArray, labels: NDArray[np.str_], vertices: list[int], chord_is_free: ChordCheck
) -> list[int]:
    """`vertices` with samples added (each at the farthest from its segment) until every segment is free.

    Neighbouring samples are free (the controller walked them), so this ends.
    """
    result = [vertices[0]]
    pending = list(reversed(vertices[1:]))
    while pending:
        lo, hi = result[-1], pending[-1]
        if hi - lo < 2 or chord_is_free(q[lo], q[hi], str(labels[lo + 1])):
            result.append(pending.pop())
            continue
        pending.append(lo + 1 + int(np.argmax(_distances(q[lo : hi + 1]))))
    return result


def _shortcut(
    q: FloatArray, labels: NDArray[np.str_], joint_space: BoolArray, vertices: list[int], chord_is_free: ChordCheck
) -> list[int]:
    """`vertices` without those inside a joint-space stretch of one phase that a free segment goes past:
    from each vertex kept, straight to the farthest vertex it can reach."""
    kept = [vertices[0]]
    i = 0
    while i < len(vertices) - 1:
        j = i + 1
        for far in range(len(vertices) - 1, i + 1, -1):
            lo, hi = vertices[i], vertices[far]
            span = slice(lo + 1, hi + 1)
            if not joint_space[span].all() or np.any(labels[span] != labels[lo + 1]):
                continue
            if chord_is_free(q[lo], q[hi], str(labels[lo + 1])):
                j = far
                break
        kept.append(vertices[j])
        i = j
    return kept


def _distances(q: FloatArray) -> FloatArray:
    """Joint-space distance of the inner samples of `q` (n, 6) from the chord between its ends."""
    chord = q[-1] - q[0]
    inner = q[1:-1] - q[0]
    length2 = float(chord @ chord)
    if length2 > 0.0:
        t = np.clip(inner @ chord / length2, 0.0, 1.0)
        inner = inner - t[:, None] * chord
    distances: FloatArray = np.linalg.norm(inner, axis=1)
    return distances


def _simplify(q: FloatArray, tolerance: float) -> list[int]:
    """Ramer-Douglas-Peucker: indices of the samples kept so that every sample lies within `tolerance` of the
    polyline through them (Euclidean joint-space distance to the chord it is replaced by)."""
    keep = {0, len(q) - 1}
    stack = [(0, len(q) - 1)]
    while stack:
        lo, hi = stack.pop()
        if hi - lo < 2:
            continue
        distance = _distances(q[lo : hi + 1])
        worst = int(np.argmax(distance))
        if distance[worst] > tolerance:
            middle = lo + 1 + worst
            keep.add(middle)
            stack.extend(((lo, middle), (middle, hi)))
    return sorted(keep)
