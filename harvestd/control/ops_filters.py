"""The paper's feasibility filters over the yaw samples: W_C, the held truss's ways out (`ways_out`), and
W_U, the arm's reach at the pick pose and its waypoints (`reachable_waypoints`); and why each sub-space
they remove is removed (`sub_space_rejection`)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from harvestd.control.kinematics import ArmKinematics
from harvestd.control.ops_types import OpsParams, SubSpace, WaysOut
from harvestd.control.pick_poses import PickPoses
from harvestd.control.rejections import Filter, Reason, Rejection
from harvestd.control.subspaces import Sweeps, body_direction
from harvestd.control.transforms import approach_poses

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# W_C's other ways out: towards the base's axis, turned by these (rad), tried where the approach axis has none.
_EXIT_TURNS = tuple(math.radians(d) for d in (0.0, -30.0, 30.0, -60.0, 60.0, -90.0, 90.0))
_EXIT_DISTINCT = math.radians(10.0)  # a way out this near the approach axis's is the one already tried


def reachable_waypoints(
    kinematics: ArmKinematics,
    params: OpsParams,
    pick: FloatArray,
    yaws: FloatArray,
    y_up: bool,
    lifts: FloatArray,
    exit_directions: FloatArray,
) -> NDArray[np.bool_]:
    """Per yaw (tool y up or down): IK solutions exist at the pick pose, the nearest entry, the lift point
    and the nearest exit (out along `exit_directions` (n, 2))."""
    if not len(yaws):
        return np.zeros(0, dtype=bool)
    p = params
    back = body_direction(yaws)  # (n, 3)
    out = np.column_stack((exit_directions, np.zeros(len(yaws))))
    raised = pick + lifts[:, None] * np.array([0.0, 0.0, 1.0])
    points = np.stack(
        (np.broadcast_to(pick, back.shape), pick + p.entry_distance * back, raised, raised + p.exit_distance * out),
        1,
    )
    poses = approach_poses(points, yaws[:, None], y_up)
    reachable: BoolArray = np.all(kinematics.reachable(poses), axis=1)
    return reachable


def ways_out(
    params: OpsParams,
    poses: PickPoses,
    sweeps: Sweeps,
    pick: FloatArray,
    yaws: FloatArray,
    live: BoolArray,
    owner: NDArray[np.int_],
    enters: BoolArray,
) -> WaysOut:
    """W_C's ways out per yaw the arm reaches (`live`) and the gripper `enters` at (NaN lifts elsewhere):
    back along the approach axis, lifted by the least lift that frees it; in a sub-space (`owner`)
    where no yaw has one, out towards the base and turned from it by `_EXIT_TURNS`, the gripper keeping
    its yaw (the first free, least lifted)."""
    p = params
    back = body_direction(yaws)[:, :2]
    distance = poses.back_distance(pick, back, p.exit_distance)
    rows = np.flatnonzero(live & enters)
    tested = sweeps.exits(yaws[rows], distance[rows])
    lift = np.full(len(yaws), np.nan)
    best = np.full(len(yaws), -np.inf)
    margin = np.full(len(yaws), -np.inf)
    lift[rows], best[rows], margin[rows] = tested.lift, tested.truss_clearance, tested.gripper_margin
    along_axis = dataclasses.replace(tested, lift=lift, truss_clearance=best, gripper_margin=margin)
    direction = back.copy()
    best, margin, lift = best.copy(), margin.copy(), lift.copy()
    towards = math.atan2(-pick[1], -pick[0])
    closed = ~np.isin(owner, owner[live & ~np.isnan(lift)])  # the sub-spaces without a straight way out
    for turn in _EXIT_TURNS:
        missing = np.flatnonzero(live & enters & closed & np.isnan(lift))
        if not len(missing) or along_axis.start_clearance <= 0.0:
            break
        u = np.array([math.cos(towards + turn), math.sin(towards + turn)])
        missing = missing[back[missing] @ u < math.cos(_EXIT_DISTINCT)]  # not the way already tried
        if not len(missing):
            continue
        d = poses.back_distance(pick, u[None], p.exit_distance)
        found = sweeps.exits(yaws[missing], np.full(len(missing), d[0]), u)
        ok = ~np.isnan(found.lift)
        lift[missing[ok]] = found.lift[ok]
        direction[missing[ok]] = u
        distance[missing[ok]] = d[0]
        best[missing] = np.maximum(best[missing], found.truss_clearance)
        margin[missing] = np.maximum(margin[missing], found.gripper_margin)
    tried = dataclasses.replace(along_axis, truss_clearance=best, gripper_margin=margin)
    return WaysOut(lift, direction, distance, tried)


def sub_space_rejection(
    params: OpsParams,
    mine: NDArray[np.bool_],
    live: NDArray[np.bool_],
    has_exit: NDArray[np.bool_],
    enters: NDArray[np.bool_],
    reachable: NDArray[np.bool_],
    ways_out: WaysOut,
    entry: FloatArray,
    arm_clear: bool,
) -> Rejection | None:
    """Why a sub-space is not in W_D: out of reach at every yaw, the gripper unable to enter at any, no
    way out for the truss (W_C), the waypoints out of reach, the arm touching a stem at the pick pose:
    the first that removes it."""
    g = params.sweep
    exits = ways_out.check
    if not (mine & live).any():
        detail = "no IK solution within the joint limits at the pick pose for any yaw"
        return Rejection(Filter.W_U, Reason.NO_IK_AT_PICK, detail)
    if not (mine & live & enters).any():
        best = float(np.max(entry[mine & live]))
        return Rejection(
            Filter.W_U,
            Reason.GRIPPER_CANNOT_ENTER,
            f"the gripper cannot enter: its clearance on the way in is at best {best * 1000:.0f} mm "
            f"(needs {g.gripper_clearance * 1000:.0f} mm, and d1 = {g.d1 * 1000:.0f} mm at the entry waypoint)",
        )
    if not (mine & has_exit).any():
        if exits.start_clearance <= 0.0:
            return Rejection(
                Filter.W_C,
                Reason.TRUSS_OVERLAPS_STEM,
                f"the truss as it hangs at the pick point already overlaps a stem "
                f"({exits.start_clearance * 1000:.0f} mm)",
            )
        tried = mine & live & enters
        lifted = f", lifted up to {max(params.lifts) * 1000:.0f} mm" if max(params.lifts) > 0 else ""
        prefix = f"no way out for the truss{lifted}, back along the approach axis or towards the base: "
        short = float(np.max(exits.gripper_margin[tried]))
        if np.isfinite(short):
            short_mm = -short * 1000
            detail = f"{prefix}the truss would pass, the gripper falls {short_mm:.0f} mm short of its clearance"
            return Rejection(Filter.W_C, Reason.NO_WAY_OUT, detail)
        best = float(np.max(exits.truss_clearance[tried]))
        needs = exits.required * 1000
        detail = f"{prefix}the truss comes within {best * 1000:.0f} mm of a stem, needs {needs:.0f} mm"
        return Rejection(Filter.W_C, Reason.NO_WAY_OUT, detail)
    if not (mine & has_exit & reachable).any():
        detail = "no IK solution within the joint limits at the pick pose and waypoints for any yaw"
        return Rejection(Filter.W_U, Reason.NO_IK_AT_WAYPOINTS, detail)
    if not arm_clear:
        detail = "the arm would touch a stem at every reachable pick pose"
        return Rejection(Filter.W_U, Reason.ARM_TOUCHES_STEM, detail)
    return None


def no_feasible_reason(sub_spaces: tuple[SubSpace, ...]) -> str:
    parts = "; ".join(
        f"sub-space {s.index} [{math.degrees(s.theta_range[0]):.0f}, {math.degrees(s.theta_range[1]):.0f}] deg: "
        f"{s.rejection}"
        for s in sub_spaces
    )
    return f"no feasible sub-space ({parts})"
