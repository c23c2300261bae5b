"""The search for a pick on the true stems: a witness that one exists.

A witness is a pick configuration (the TCP at the pick point, the approach axis horizontal at some
yaw, the tool's y axis down or up) with the arm clear of the stems; the last `FINAL_APPROACH` of the
way in straight along the approach axis; a free way from the start to where that line begins (the
gripper, wrist and forearm); and a free way out with the truss hanging under the TCP, to a
configuration clear of the plant (the TCP within `CLEAR_RADIUS` of the base's axis at a height within
`CLEAR_HEIGHTS`, every capsule `CLEAR_DISTANCE` from every stem). Free means `MARGIN` from the stems
and the ground, or half what a leg's ends keep where that is less. The way out is first tried
straight (up, then out: `lifted_exit`), the rest by OMPL's RRT-Connect with a generous budget.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import ompl.base as ob
import ompl.geometric as og
import ompl.util as ou
from numpy.typing import ArrayLike, NDArray

from harvestd.benchmarking.truth.arm import horizontal_rotation
from harvestd.benchmarking.truth.motion import MotionCheck
from harvestd.benchmarking.truth.world import TruthWorld

FloatArray = NDArray[np.float64]

MARGIN = 0.005  # m
FINAL_APPROACH = 0.05  # m straight along the approach axis onto the pick
CLEAR_RADIUS = 0.30  # m: a way out ends with the TCP this near the base's axis ...
CLEAR_HEIGHTS = (0.0, 0.8)  # m: ... between these heights ...
CLEAR_DISTANCE = 0.05  # m: ... and every capsule this far from the stems
YAW_STEP_DEG = 5.0
_SEEDS = 24  # IK seeds per pick pose
_LINE_STEPS = 10  # IK steps along the final approach
_LINE_JUMP = 0.15  # rad: a larger joint change between two steps of the line leaves the IK branch
_LINE_ITERATIONS = 16
_LINE_STEP = 0.01  # m between the IK steps of a straight way out
_LIFTS = tuple(0.05 * k for k in range(9))  # m: the lifts a straight way out tries
_DIRECTIONS = 12
_OUT = 0.3  # m: a straight way out ends this far out horizontally (then in free space, sampled)
_CLEAR_SAMPLES = 40000
_CLEAR_GOALS = 24
_LEG_BUDGET_S = 3.0
_PICKS_TRIED = 12
_BUDGET_S = 60.0

_seeded = False


@dataclass(frozen=True)
class PickPose:
    q: FloatArray  # at the pick
    line: FloatArray  # (k, 6): from FINAL_APPROACH back on the axis to q
    theta: float
    y_up: bool
    room: float  # the clearance at the pick with the truss hanging, m


@dataclass(frozen=True)
class Witness:
    pick: PickPose
    approach: FloatArray  # (n, 6) from the start to line[0]
    retract: FloatArray  # (m, 6) from the pick to a configuration clear of the plant


def seed_ompl(seed: int) -> None:
    """OMPL's one process-wide seed, set before anything samples (later calls do nothing)."""
    global _seeded
    if not _seeded:
        ou.setLogLevel(ou.LOG_NONE)
        ou.RNG.setSeed(int(seed))
        _seeded = True


def pick_poses(world: TruthWorld, pick: ArrayLike, q_init: ArrayLike, rng: np.random.Generator) -> list[PickPose]:
    """Every pick configuration found (each yaw every `YAW_STEP_DEG`, either way up) whose arm keeps
    `MARGIN` from the stems and whose straight final approach is free."""
    arm = world.arm
    p = np.asarray(pick, dtype=float)
    yaws = np.radians(np.arange(-180.0, 180.0, YAW_STEP_DEG))
    thetas = np.concatenate((yaws, yaws))
    ups = np.concatenate((np.zeros(len(yaws), dtype=bool), np.ones(len(yaws), dtype=bool)))
    rotations = horizontal_rotation(thetas, ups)
    seeds = np.vstack((np.asarray(q_init, dtype=float), rng.uniform(arm.lower, arm.upper, (_SEEDS - 1, 6))))
    solutions = arm.solve(rotations, np.broadcast_to(p, (len(thetas), 3)), seeds)
    arm_check = MotionCheck(world, False, MARGIN)
    candidates = [
        (float(theta), bool(up), R, q)
        for theta, up, R, found in zip(thetas, ups, rotations, solutions, strict=True)
        for q in found[arm_check.clearance(found) >= MARGIN]
    ]
    if not candidates:
        return []
    R_all = np.array([c[2] for c in candidates])
    lines = _final_lines(world, p, R_all, np.array([c[3] for c in candidates]))
    room = world.clearance(np.array([c[3] for c in candidates]), True)
    return [
        PickPose(q, line, theta, up, float(r))
        for (theta, up, _, q), line, r in zip(candidates, lines, room, strict=True)
        if line is not None and r > 0.0 and arm_check.path_free(line)
    ]


def _final_lines(world: TruthWorld, pick: FloatArray, R: FloatArray, q_pick: FloatArray) -> list[FloatArray | None]:
    """Per pick configuration (n, 6): configurations every FINAL_APPROACH / _LINE_STEPS back along its
    approach axis on its branch, ordered towards the pick; None where the branch breaks off."""
    offsets = -(FINAL_APPROACH * np.arange(1, _LINE_STEPS + 1) / _LINE_STEPS)[None, :, None] * R[:, None, :, 2]
    paths, ok = _follow(world, R, pick + offsets, q_pick)
    return [path[::-1] if good else None for path, good in zip(paths, ok, strict=True)]


def _follow(
    world: TruthWorld, R: FloatArray, points: FloatArray, q_start: FloatArray
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """IK along polylines of TCP points (n, k, 3) at fixed rotations (n, 3, 3) from configurations (n, 6):
    the paths (n, k + 1, 6) and whether each stayed on its branch throughout."""
    steps = [q_start]
    ok = np.ones(len(q_start), dtype=bool)
    for k in range(points.shape[1]):
        q, solved = world.arm.follow(R, points[:, k], steps[-1], iterations=_LINE_ITERATIONS)
        ok &= solved & (np.abs(q - steps[-1]).max(axis=1) <= _LINE_JUMP)
        steps.append(q)
    return np.stack(steps, axis=1), ok


def lifted_exit(world: TruthWorld, pick: FloatArray, pose: PickPose, check: MotionCheck) -> FloatArray | None:
    """A straight way out at the pick's yaw: up by the least of `_LIFTS` that frees one, then out
    horizontally `_OUT` in one of `_DIRECTIONS` (nearest the way to the base first), or None."""
    R = horizontal_rotation(pose.theta, pose.y_up)[None]
    steps = round(_LIFTS[-1] / _LINE_STEP)
    up = pick + np.zeros((1, steps, 3))
    up[0, :, 2] += _LINE_STEP * np.arange(1, steps + 1)
    up_path, up_ok = _follow(world, R, up, pose.q[None])
    towards_base = math.atan2(-pick[1], -pick[0])
    angles = towards_base + np.radians(np.arange(0.0, 360.0, 360.0 / _DIRECTIONS))
    angles = angles[np.argsort(np.abs((angles - towards_base + math.pi) % (2 * math.pi) - math.pi), kind="stable")]
    directions = np.stack((np.cos(angles), np.sin(angles), np.zeros_like(angles)), axis=1)
    out_steps = round(_OUT / _LINE_STEP)
    along = _LINE_STEP * np.arange(1, out_steps + 1)
    for lift in _LIFTS:
        k = round(lift / _LINE_STEP)
        rise = up_path[0, : k + 1]
        if not (up_ok[0] or k == 0) or not check.path_free(rise):
            break
        top = pick + np.array([0.0, 0.0, lift])
        points = top + along[None, :, None] * directions[:, None, :]
        paths, ok = _follow(
            world, np.repeat(R, len(directions), axis=0), points, np.repeat(rise[-1:], len(directions), axis=0)
        )
        for path in paths[ok]:
            if check.path_free(path):
                return np.concatenate((rise, path[1:]))
    return None


def clear_configurations(world: TruthWorld, rng: np.random.Generator) -> FloatArray:
    """Configurations clear of the plant with the truss held: where a way out may end."""
    arm = world.arm
    q = rng.uniform(arm.lower, arm.upper, (_CLEAR_SAMPLES, 6))
    tcp = arm.frames(q).tcp
    near = (
        (np.hypot(tcp[:, 0], tcp[:, 1]) <= CLEAR_RADIUS)
        & (tcp[:, 2] >= CLEAR_HEIGHTS[0])
        & (tcp[:, 2] <= CLEAR_HEIGHTS[1])
    )
    q = q[near]
    q = q[world.clearance(q, True) >= CLEAR_DISTANCE]
    return q[:_CLEAR_GOALS]


class _Validator(ob.MotionValidator):
    def __init__(self, si: ob.SpaceInformation, check: MotionCheck) -> None:
        super().__init__(si)
        self._check = check

    def checkMotion(self, s1: ob.State, s2: ob.State) -> bool:
        return self._check.motion_free(_array(s1), _array(s2))


def connect(check: MotionCheck, start: FloatArray, goals: FloatArray, budget_s: float) -> FloatArray | None:
    """A free path (n, 6) from `start` to one of `goals` by RRT-Connect within `budget_s`, or None."""
    arm = check.world.arm
    space = ob.RealVectorStateSpace(6)
    bounds = ob.RealVectorBounds(6)
    for j in range(6):
        bounds.setLow(j, float(arm.lower[j]))
        bounds.setHigh(j, float(arm.upper[j]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(lambda state: check.state_free(_array(state)))
    si.setMotionValidator(_Validator(si, check))
    si.setup()
    pdef = ob.ProblemDefinition(si)
    pdef.addStartState(_state(space, start))
    goal = ob.GoalStates(si)
    for q in goals:
        goal.addState(_state(space, q))
    pdef.setGoal(goal)
    planner = og.RRTConnect(si)
    planner.setProblemDefinition(pdef)
    planner.setup()
    planner.solve(ob.timedPlannerTerminationCondition(budget_s))
    if not pdef.hasExactSolution():
        return None
    path = pdef.getSolutionPath()
    return np.array([_array(path.getState(k)) for k in range(path.getStateCount())])


def find_witness(
    world: TruthWorld, pick: ArrayLike, q_init: ArrayLike, rng: np.random.Generator, budget_s: float = _BUDGET_S
) -> tuple[Witness | None, str]:
    """A witness that the pick exists, or None and what the search found instead."""
    started = time.perf_counter()
    q0 = np.asarray(q_init, dtype=float)
    poses = pick_poses(world, pick, q0, rng)
    if not poses:
        return None, "no pick configuration found with the arm clear of the stems and a straight final approach"
    clear = clear_configurations(world, rng)
    if not len(clear):
        return None, "no configuration found clear of the plant"
    start_clearance = float(world.clearance(q0, False)[0])
    tried: list[PickPose] = []
    for pose in sorted(poses, key=lambda p: -p.room):
        if len(tried) >= _PICKS_TRIED or time.perf_counter() - started > budget_s:
            break
        if any(t.y_up == pose.y_up and abs(t.theta - pose.theta) < math.radians(10.0) for t in tried):
            continue
        tried.append(pose)
        out = MotionCheck(world, True, min(MARGIN, 0.5 * pose.room))
        retract = _way_out(world, np.asarray(pick, dtype=float), pose, out, clear)
        if retract is None:
            continue
        into = MotionCheck(world, False, min(MARGIN, 0.5 * start_clearance))
        approach = connect(into, q0, pose.line[:1], _LEG_BUDGET_S)
        if approach is not None:
            return Witness(pose, approach, retract), ""
    return None, (
        f"no way in and out found for {len(tried)} of {len(poses)} pick configurations "
        f"in {time.perf_counter() - started:.0f} s"
    )


def _way_out(
    world: TruthWorld, pick: FloatArray, pose: PickPose, check: MotionCheck, clear: FloatArray
) -> FloatArray | None:
    """Straight up and out, then sampled to a clear configuration; else sampled all the way."""
    straight = lifted_exit(world, pick, pose, check)
    if straight is not None:
        rest = connect(check, straight[-1], clear, _LEG_BUDGET_S)
        if rest is not None:
            return np.concatenate((straight, rest[1:]))
    return connect(check, pose.q, clear, _LEG_BUDGET_S)


def _state(space: ob.RealVectorStateSpace, q: FloatArray) -> ob.State:
    state = space.allocState()
    for j in range(6):
        state[j] = float(q[j])
    return state


def _array(state: ob.State) -> FloatArray:
    return np.array([state[j] for j in range(6)])
