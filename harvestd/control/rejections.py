"""Why OPS turned a pick down, as values: which test did it (`Filter`), what it found (`Reason`) and the
figures behind it in words (`detail`), so that outcomes are decided on the first two, never on the words."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class Filter(StrEnum):
    """The test that turned a pick down: the paper's feasibility filters, or the searches after them."""

    SUB_SPACES = "sub-spaces"  # eq. 4 left no approach yaw
    W_U = "W_U"  # the arm's reach (IK within the joint limits) and the gripper's way in
    W_C = "W_C"  # the held truss's way out
    PATH = "path"  # the waypoints and free-space moves of one pick candidate
    FALLBACK = "fallback"  # the sampling fallback over the same model
    PLACE = "place"  # the place pose


class Reason(StrEnum):
    """What the test found."""

    NO_APPROACH_YAW = "no_approach_yaw"
    NO_IK_AT_PICK = "no_ik_at_pick"
    NO_IK_AT_WAYPOINTS = "no_ik_at_waypoints"
    GRIPPER_CANNOT_ENTER = "gripper_cannot_enter"
    ARM_TOUCHES_STEM = "arm_touches_stem"
    TRUSS_OVERLAPS_STEM = "truss_overlaps_stem"
    NO_WAY_OUT = "no_way_out"
    FENCED_IN = "fenced_in"
    OFF_BRANCH = "off_branch"  # a waypoint's configuration is not on the pick configuration's IK branch
    TIP_NEAR_STEM = "tip_near_stem"
    GRIPPER_SWEEP_TOUCHES = "gripper_sweep_touches"
    NO_FREE_WAY = "no_free_way"
    PLACE_UNREACHABLE = "place_unreachable"
    OUT_OF_BUDGET = "out_of_budget"


@dataclass(frozen=True)
class Rejection:
    filter: Filter
    reason: Reason
    detail: str  # for people: what was found, with its figures

    def __str__(self) -> str:
        return f"{self.filter}: {self.detail}" if self.filter in (Filter.W_U, Filter.W_C) else self.detail
