"""The controller's path, re-timed at the joint limits.

The task-priority controller finds a good path (around the stems, onto the approach line, with the
yaw aligned) but walks it slowly: its sigmoid gains and its convergence onto each waypoint spend
most of the pick creeping. The path is kept and its timing replaced by the one the baselines get
(`time_parameterization`): each stretch between the waypoints the plan stops at (pick, lift, place)
is thinned to the joint-space polyline within `controller.retime_path_tolerance` of the controller's
samples, and ruckig runs it at the speed, acceleration and jerk limits, blending through the inner
vertices within `controller.retime_blend_radius` (shrunk where the blend collides; when nothing
passes, a smaller radius and finer polylines are tried). The cut dwell stays at the pick
configuration. Every new sample is checked against the modelled stems as the rollout's were (the
arm, and the held truss from the first retract sample on), and must keep `controller.retime_clearance`
or, where the controller came nearer in that phase, as near as it came.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise

import numpy as np
from numpy.typing import NDArray

from harvestd.control.collision import RobotCapsules, StemObstacles, clearance
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimits
from harvestd.control.ops import Phase
from harvestd.control.time_parameterization import Dwell, Move, TimedTrajectory, TrajectoryError, time_parameterize

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_HOLDING = (Phase.RETRACT.value, Phase.PLACE.value)
# After the configured blend radius and path tolerance: the radius over `_TIGHTEN` with `_ATTEMPTS` path
# tolerances, each `_TIGHTEN` times finer (a coarse polyline may cut a corner the controller went round).
_ATTEMPTS = 3
_TIGHTEN = 2.0


def retime(
    q: FloatArray,
    phase: Sequence[str],
    stops: Sequence[int],
    limits: JointLimits,
    dt: float,
    cut_dwell_s: float,
    path_tolerance: float,
    blend_radius: float,
    keep_clearance: float,
    stems: StemObstacles,
    kinematics: ArmKinematics,
    capsules: RobotCapsules,
) -> TimedTrajectory:
    """The path of the samples `q` (N, 6) re-timed, resting at the sample indices `stops` (the last included).

    The cut samples (the controller braking at the pick pose) become a dwell of `cut_dwell_s` at the
    last of them. Raises `TrajectoryError` when no timing keeps clear of the stems.
    """
    labels = np.asarray(phase)
    cut = np.flatnonzero(labels == Phase.CUT.value)
    if not cut.size:
        raise ValueError("the path has no cut")
    # The pick is passed on the way to where the braking ends (a fraction of a millimetre on).
    ends = sorted({*(int(s) for s in stops if s < cut[0] - 1 or s > cut[-1]), int(cut[-1]), len(q) - 1})
    # Cutting the controller's corners must not bring the arm nearer the stems than the controller came
    # in that phase, or than `keep_clearance` where it stayed farther: the model is only a model.
    holding = np.isin(labels, _HOLDING)
    walked = clearance(kinematics, q, stems, capsules, holding) if len(stems) else np.full(len(q), np.inf)
    labels_for_check = np.where(labels == Phase.CUT.value, Phase.APPROACH.value, labels)
    least = {
        str(label): min(keep_clearance, float(walked[labels_for_check == label].min()))
        for label in np.unique(labels_for_check)
    }

    def motion_is_free(stretch: FloatArray, label: str) -> BoolArray:
        if not len(stems):
            return np.ones(len(stretch), dtype=bool)
        return clearance(kinematics, stretch, stems, capsules, label in _HOLDING) >= least[label]

    attempts = [(blend_radius, path_tolerance)]
    attempts += [(blend_radius / _TIGHTEN, path_tolerance / _TIGHTEN**k) for k in range(_ATTEMPTS)]
    for radius, tolerance in attempts:
        program: list[Move | Dwell] = []
        start = 0
        for end in ends:
            if end > start:
                program.append(_thinned_move(q[start : end + 1], labels[start : end + 1], tolerance))
            if end == cut[-1]:
                program.append(Dwell(Phase.CUT.value, cut_dwell_s))
            start = end
        try:
            timed = time_parameterize(program, limits, dt, radius, motion_is_free)
        except TrajectoryError:
            continue
        # time_parameterize's last resort (every vertex an exact stop) is not checked again: check it here.
        timed_labels = np.where(np.asarray(timed.phase) == Phase.CUT.value, Phase.APPROACH.value, timed.phase)
        if all(motion_is_free(timed.q[timed_labels == label], str(label)).all() for label in np.unique(timed_labels)):
            return timed
    raise TrajectoryError(f"no re-timed path down to {tolerance:g} rad keeps clear of the stems")


def _thinned_move(q: FloatArray, labels: NDArray[np.str_], tolerance: float) -> Move:
    """The polyline through `q` within `tolerance` (rad) of every sample, a vertex at each change of phase.

    A segment takes the label of the samples it replaces (their phase after its start vertex); the cut's
    braking samples, ending the approach, count as approach.
    """
    labels = np.where(labels == Phase.CUT.value, Phase.APPROACH.value, labels)
    changes = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    # A sample labelled with the phase its move belongs to: the vertex where a phase starts is its last sample before.
    bounds = [0, *(int(c) - 1 for c in changes if c - 1 > 0), len(q) - 1]
    vertices: set[int] = {0}
    for lo, hi in pairwise(bounds):
        if hi > lo:
            vertices.update(lo + i for i in _simplify(q[lo : hi + 1], tolerance)[1:])
    ordered = sorted(vertices)
    segment_labels = tuple(str(labels[min(b + 1, len(q) - 1)]) for b in ordered[:-1])
    return Move(q[ordered].copy(), segment_labels)


def _simplify(q: FloatArray, tolerance: float) -> list[int]:
    """Ramer-Douglas-Peucker: indices of the samples kept so that every sample lies within `tolerance` of the
    polyline through them (Euclidean joint-space distance to the chord it is replaced by)."""
    keep = {0, len(q) - 1}
    stack = [(0, len(q) - 1)]
    while stack:
        lo, hi = stack.pop()
        if hi - lo < 2:
            continue
        chord = q[hi] - q[lo]
        inner = q[lo + 1 : hi] - q[lo]
        length2 = float(chord @ chord)
        if length2 > 0.0:
            t = np.clip(inner @ chord / length2, 0.0, 1.0)
            distance = np.linalg.norm(inner - t[:, None] * chord, axis=1)
        else:
            distance = np.linalg.norm(inner, axis=1)
        worst = int(np.argmax(distance))
        if distance[worst] > tolerance:
            middle = lo + 1 + worst
            keep.add(middle)
            stack.extend(((lo, middle), (middle, hi)))
    return sorted(keep)
