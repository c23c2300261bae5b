"""Did a trajectory pick the truss? Judged on the true stems with the truth's own arm and capsules.

A pick succeeds when, at every `cut` sample, the TCP is within `PICK_TOLERANCE_M` of the true pick
point with the approach axis and the blades within `TILT_TOLERANCE_DEG` of horizontal; nothing
touches a true stem or the ground, the gripper, wrist and forearm always and the truss from the first
`retract` sample on, between samples as well as at them; and the last sample leaves the truss over
the bin (the TCP within `PLACE_TOLERANCE_M` of the place point).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.benchmarking.truth.arm import TruthArm
from harvestd.benchmarking.truth.world import ToolShape, TruthWorld
from harvestd.config import Config
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]

PICK_TOLERANCE_M = 0.005
TILT_TOLERANCE_DEG = 2.0
PLACE_TOLERANCE_M = 0.01
HOLDING_PHASES = ("retract", "place")
_BETWEEN = 0.001  # m: where two samples are not certified free, the motion between is checked this finely


@dataclass(frozen=True)
class PickCheck:
    success: bool
    reason: str  # empty on success
    min_clearance_m: float  # the smallest over the whole trajectory (at most the truth's cap)
    pick_error_m: float
    approach_tilt_deg: float  # the approach axis or the blades from horizontal, whichever is more
    collided: bool


class TruthJudge:
    """Checks trajectories of one arm and tool against true stems."""

    def __init__(self, config: Config) -> None:
        self.arm = TruthArm.from_config(config)
        self.tool = ToolShape.from_config(config.tool)

    def check(
        self,
        q: ArrayLike,
        phase: Sequence[str],
        stems: Sequence[StemCurve],
        ground_z: float,
        pick_point: ArrayLike,
        place_point: ArrayLike | None = None,
    ) -> PickCheck:
        qs = np.asarray(q, dtype=float).reshape(-1, 6)
        if len(qs) != len(phase):
            raise ValueError(f"{len(qs)} samples but {len(phase)} phase labels")
        labels = np.asarray(phase)
        holding = np.zeros(len(qs), dtype=bool)
        retracting = np.flatnonzero(labels == "retract")
        if retracting.size:
            holding[retracting[0] :] = True
        world = TruthWorld(self.arm, self.tool, stems, ground_z)
        clearance = self._clearance(world, qs, holding)
        first_touch = int(np.argmax(clearance <= 0.0)) if np.any(clearance <= 0.0) else None
        min_clearance = float(clearance.min()) if len(qs) else math.nan
        collided = first_touch is not None
        cut = np.flatnonzero(labels == "cut")
        if not cut.size:
            return PickCheck(False, "the trajectory has no cut", min_clearance, math.nan, math.nan, collided)
        frames = self.arm.frames(qs[cut])
        error = float(np.max(np.linalg.norm(frames.tcp - np.asarray(pick_point, dtype=float), axis=1)))
        axis_tilt = np.abs(frames.tool[:, 2, 2])  # the approach axis's vertical part
        blades_tilt = np.sqrt(np.maximum(0.0, 1.0 - frames.tool[:, 2, 1] ** 2))  # tool y off the vertical
        tilt = math.degrees(math.asin(min(1.0, float(np.max(np.maximum(axis_tilt, blades_tilt))))))
        if error > PICK_TOLERANCE_M:
            reason = f"cuts {error * 1000:.1f} mm from the pick point"
        elif tilt > TILT_TOLERANCE_DEG:
            reason = f"approach axis or blades {tilt:.1f} deg from horizontal"
        elif first_touch is not None:
            reason = (
                f"touches a stem or the ground during {phase[first_touch]} ({clearance[first_touch] * 1000:.1f} mm)"
            )
        elif (
            place_point is not None
            and (miss := float(np.linalg.norm(self.arm.frames(qs[-1]).tcp[0] - np.asarray(place_point, dtype=float))))
            > PLACE_TOLERANCE_M
        ):
            reason = f"ends {miss * 1000:.0f} mm from the place point"
        else:
            reason = ""
        return PickCheck(not reason, reason, min_clearance, error, tilt, collided)

    def _clearance(self, world: TruthWorld, q: FloatArray, holding: NDArray[np.bool_]) -> FloatArray:
        """Per sample: its clearance, or the least between it and the one before where that is not certified
        (with the truss as held at the later one)."""
        clearance = world.clearance(q, holding)
        if len(q) < 2:
            return clearance
        levers = self.arm.lever_arms(self.tool.truss_bottom)
        sweep = np.abs(np.diff(q, axis=0)) @ levers
        doubtful = np.flatnonzero(clearance[:-1] + clearance[1:] < sweep)
        for i in doubtful:
            count = max(2, math.ceil(float(sweep[i]) / _BETWEEN))
            between = q[i] + np.linspace(0.0, 1.0, count + 1)[1:-1, None] * (q[i + 1] - q[i])
            clearance[i + 1] = min(clearance[i + 1], float(world.clearance(between, holding[i + 1]).min()))
        return clearance
