"""The bench's judge: a planned trajectory against the scene's ground truth, whatever planner made it.

A pick succeeds when the trajectory cuts at the true pick point (TCP within 5 mm of it and the
approach axis within 2 degrees of horizontal at every `cut` sample, while the cutter closes) and no
sample touches a ground-truth stem: the gripper, wrist and forearm capsules always, the held truss
from the first `retract` sample on (the same collision geometry the planners use, on the true stems
instead of the modelled ones).

The greenhouse's true stems run from the ground to the wire, most of them far from the arm. Only
their parts within `_REACH` of the robot's capsules over the whole trajectory can touch it, so the
check keeps the stems whose axis enters the capsules' bounding box grown by that much, cut to the
box's height range: clearances below `_REACH` are exact, larger ones are reported as at least that.

`cycle_floor` is what no planner can beat on a pick: the time-optimal motions from rest to rest
between the stops every pick makes (start, cut, place), the stems ignored, with the cut dwell.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.control.collision import RobotCapsules, StemObstacles
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimits
from harvestd.control.time_parameterization import minimum_duration
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]

PICK_TOLERANCE_M = 0.005
TILT_TOLERANCE_DEG = 2.0
HOLDING_PHASES = ("retract", "place")
_REACH = 0.25  # m: stem parts farther than this from every capsule are left out of the check
_BATCH = 256  # configurations per clearance call


@dataclass(frozen=True)
class PickCheck:
    success: bool
    reason: str  # empty on success
    min_clearance_m: float  # the smallest over all samples (at most _REACH)
    pick_error_m: float
    approach_tilt_deg: float
    collided: bool


class GroundTruthJudge:
    """Checks trajectories of one arm and tool against true stems."""

    def __init__(self, kinematics: ArmKinematics, capsules: RobotCapsules) -> None:
        self.kinematics = kinematics
        self.capsules = capsules

    def check(self, q: ArrayLike, phase: Sequence[str], stems: Sequence[StemCurve], pick_point: ArrayLike) -> PickCheck:
        qs = np.asarray(q, dtype=float).reshape(-1, 6)
        if len(qs) != len(phase):
            raise ValueError(f"{len(qs)} samples but {len(phase)} phase labels")
        labels = np.asarray(phase)
        holding = np.zeros(len(qs), dtype=bool)
        retracting = np.flatnonzero(labels == "retract")
        if retracting.size:
            holding[retracting[0] :] = True
        cut = np.flatnonzero(labels == "cut")
        frames = self.kinematics.frame_poses_batch(qs)
        starts, ends = self.capsules.segments(frames, holding_truss=True)  # (T, 5, 3)
        widest = float(self.capsules.radii(holding_truss=True).max()) + max((s.radius for s in stems), default=0.0)
        grow = _REACH + widest
        obstacles = StemObstacles(_near_parts(stems, np.concatenate([starts, ends], axis=1).reshape(-1, 3), grow))
        clearance = np.full(len(qs), _REACH)
        for lo in range(0, len(qs), _BATCH):
            per_capsule = self.capsules.clearances(frames[lo : lo + _BATCH], obstacles, holding_truss=True)
            per_capsule[~holding[lo : lo + _BATCH], -1] = np.inf
            clearance[lo : lo + _BATCH] = np.minimum(per_capsule.min(axis=1), _REACH)
        min_clearance = float(clearance.min()) if len(qs) else math.nan
        collided = bool(np.any(clearance <= 0.0))
        if not cut.size:
            return PickCheck(False, "the trajectory has no cut", min_clearance, math.nan, math.nan, collided)
        tcp = frames[cut, 6, :3, 3] + self.capsules.tool_length * frames[cut, 6, :3, 2]
        error = float(np.max(np.linalg.norm(tcp - np.asarray(pick_point, dtype=float), axis=1)))
        tilt = math.degrees(math.asin(min(1.0, float(np.max(np.abs(frames[cut, 6, 2, 2]))))))
        if error > PICK_TOLERANCE_M:
            reason = f"cuts {error * 1000:.1f} mm from the pick point"
        elif tilt > TILT_TOLERANCE_DEG:
            reason = f"approach axis {tilt:.1f} deg from horizontal"
        elif collided:
            first = int(np.argmax(clearance <= 0.0))
            reason = f"touches a stem during {phase[first]} ({clearance[first] * 1000:.1f} mm)"
        else:
            reason = ""
        return PickCheck(not reason, reason, min_clearance, error, tilt, collided)


def cycle_floor(q: ArrayLike, phase: Sequence[str], limits: JointLimits, cut_dwell_s: float) -> float:
    """The shortest trajectory through this one's stops (s): from its start at rest to its cut configuration,
    the dwell, on to its last sample, each motion time-optimal within `limits` and blind to the stems.
    NaN without a cut."""
    qs = np.asarray(q, dtype=float).reshape(-1, 6)
    cut = np.flatnonzero(np.asarray(phase) == "cut")
    if not cut.size:
        return math.nan
    at_cut = qs[cut[-1]]
    return minimum_duration(qs[0], at_cut, limits) + cut_dwell_s + minimum_duration(at_cut, qs[-1], limits)


def _near_parts(stems: Sequence[StemCurve], points: FloatArray, grow: float) -> list[StemCurve]:
    """The stems whose axes enter the bounding box of `points` grown by `grow`, cut to its height.

    A stem axis outside that box is farther than `grow` from every capsule axis (capsules lie in the
    box of their end points); the axis is sampled every centimetre, hence the extra centimetre.
    """
    lo = points.min(axis=0) - grow - 0.01
    hi = points.max(axis=0) + grow + 0.01
    z = np.linspace(lo[2], hi[2], max(2, math.ceil((hi[2] - lo[2]) / 0.01) + 1))
    kept = []
    for stem in stems:
        axis = stem.centre(z)
        if np.any(np.all((axis[:, :2] >= lo[:2]) & (axis[:, :2] <= hi[:2]), axis=1)):
            z0, z1 = max(stem.z_range[0], lo[2]), min(stem.z_range[1], hi[2])
            kept.append(dataclasses.replace(stem, z_range=(z0, z1)) if z0 < z1 else stem)
    return kept
