"""What OPS takes and gives: its parameters, the sub-spaces and pick candidates it weighs, and the plan
(waypoints the controller follows, or why there are none)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from harvestd.config import Config
from harvestd.control.rejections import Rejection
from harvestd.control.subspaces import ExitCheck, SweepGeometry, body_direction, lift_heights
from harvestd.vision.environment import EnvironmentModel
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]


class PlanSearch(StrEnum):
    """Which search found a plan's waypoints: the sub-spaces and their straight moves, or the fallback."""

    STRUCTURED = "structured"
    SAMPLED = "sampled"


class Phase(StrEnum):
    APPROACH = "approach"
    CUT = "cut"
    RETRACT = "retract"
    PLACE = "place"


@dataclass(frozen=True)
class Waypoint:
    """A TCP target: position, approach yaw (tool z horizontal, tool y down or up), and how to pass it."""

    name: str  # entry, pick, lift, exit, place
    phase: Phase
    position: tuple[float, float, float]
    theta: float
    holding_truss: bool
    stop: bool  # come to rest there (pick, place) rather than pass through
    joints: tuple[float, ...] | None = None  # reach it in joint space, in this configuration (free-space moves)
    y_up: bool = False  # the tool's y axis straight up rather than down


@dataclass(frozen=True)
class SubSpace:
    """One sub-space of eq. 4 and what the filters made of it."""

    index: int
    theta_range: tuple[float, float]
    bounding_stems: tuple[int | None, int | None]
    yaws: tuple[float, ...]  # the sampled yaws
    rejection: Rejection | None  # by W_U or W_C; None when it is in W_D

    @property
    def feasible(self) -> bool:
        return self.rejection is None


@dataclass(frozen=True)
class PickCandidate:
    """A scored pick configuration (eq. 5) with its way out: lifted by `lift`, then out along `exit_direction`."""

    sub_space: int
    theta: float
    lift: float
    q: tuple[float, ...]
    score: float
    y_up: bool = False  # the tool's y axis straight up (the gripper is symmetric about its blades' plane)
    exit_direction: tuple[float, float] | None = None  # horizontal, unit; None: back along the approach axis

    def way_out(self) -> FloatArray:
        """The horizontal direction (3,) the truss leaves the plant along, after the lift."""
        if self.exit_direction is None:
            return body_direction(self.theta)
        return np.array([self.exit_direction[0], self.exit_direction[1], 0.0])


@dataclass(frozen=True)
class WaysOut:
    """Per yaw sample: the least lift with a free way out (NaN if none), the horizontal direction (n, 2) and
    distance (n,) of that way out, and the clearances found (for the refusal's reason)."""

    lift: FloatArray
    direction: FloatArray
    distance: FloatArray
    check: ExitCheck


@dataclass(frozen=True)
class OpsPlan:
    ok: bool
    reason: str | None  # for people: every rejection that led to the refusal
    pick_point: tuple[float, float, float]
    q_init: tuple[float, ...]
    stems: tuple[StemCurve, ...]
    sub_spaces: tuple[SubSpace, ...]
    chosen: PickCandidate | None
    alternatives: tuple[PickCandidate, ...]  # fallbacks: the other feasible sub-spaces' best picks, then other yaws
    T_pick: FloatArray | None  # T_d = fk(q*)
    q_place: tuple[float, ...] | None
    waypoints: tuple[Waypoint, ...]
    plan_time_s: float  # from the stem model to the waypoints (what every planner is timed on)
    environment: EnvironmentModel | None = None
    environment_time_s: float = 0.0  # from the cloud to the stem model (before any planner)
    plan_cpu_s: float = 0.0  # `plan_time_s` in CPU time of the planning thread (less hit by a busy machine)
    environment_cpu_s: float = 0.0  # `environment_time_s` likewise
    search: PlanSearch = PlanSearch.STRUCTURED  # which search found the waypoints
    rejections: tuple[Rejection, ...] = ()  # a refusal's, besides the sub-spaces': the paths' and the fallback's

    @property
    def nodes(self) -> int:
        """Waypoints of the OPS path, q_init included (the paper's 'path nodes')."""
        return 1 + len(self.waypoints) if self.ok else 0

    def sub_space(self, index: int) -> SubSpace:
        return next(s for s in self.sub_spaces if s.index == index)


@dataclass(frozen=True)
class OpsParams:
    yaw_range: tuple[float, float]
    yaw_step: float
    mu1: float
    mu2: float
    lifts: tuple[float, ...]
    place_point: tuple[float, float, float]
    arm_clearance: float  # wrist and forearm at the pick pose keep this from the stems
    joint_margin: float  # rad: planned configurations keep this inside the joint limits
    entry_distance: float  # the least distance of the entry waypoint back from the pick point
    exit_distance: float  # the least distance of the exit waypoint back from the pick point
    row_front_y: float  # outside the camera's crop, free-space moves keep the arm in front of (above) this y
    floor_z: float  # every move keeps the arm and the truss arm_clearance above this
    transfer_radius: float  # entry and exit lie this near the base's z axis, if the approach line comes so near
    max_transfer_distance: float  # ... but no further back than this
    sweep: SweepGeometry
    either_way_up: bool  # pick poses may have the tool's y axis up as well as down

    @classmethod
    def from_config(cls, config: Config) -> OpsParams:
        p = config.planner
        return cls(
            yaw_range=(math.radians(p.yaw_range_deg[0]), math.radians(p.yaw_range_deg[1])),
            yaw_step=math.radians(p.yaw_step_deg),
            mu1=p.mu1,
            mu2=p.mu2,
            lifts=lift_heights(config),
            place_point=(p.place_point[0], p.place_point[1], p.place_point[2]),
            arm_clearance=p.arm_clearance,
            joint_margin=math.radians(p.joint_margin_deg),
            entry_distance=p.entry_distance,
            exit_distance=p.exit_distance,
            row_front_y=p.row_front_y,
            floor_z=p.floor_z,
            transfer_radius=p.transfer_radius,
            max_transfer_distance=p.max_transfer_distance,
            sweep=SweepGeometry.from_config(config),
            either_way_up=config.tool.either_way_up,
        )
