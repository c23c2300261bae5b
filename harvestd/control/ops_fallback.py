"""OPS's sampling fallback, where the sub-spaces' structured search found no path: over the same stem model
and free space, the best pick poses at every yaw the arm reaches, entered from nearer, left by W_C's
straight way out or by a sampled route with the truss held, within `planner.fallback_moves` checks."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from harvestd.control.collision import StemObstacles
from harvestd.control.free_space import MoveBudget, OutOfMoves, Search, Surroundings, first_routed
from harvestd.control.joint_routes import sampled_route
from harvestd.control.ops_types import Phase, PickCandidate, Waypoint, WaysOut
from harvestd.control.pick_poses import ALTERNATIVE_YAW_GAP
from harvestd.control.rejections import Filter, Reason, Rejection
from harvestd.control.subspaces import Sweeps, body_direction, fence
from harvestd.control.transforms import approach_poses, as_point

if TYPE_CHECKING:
    from harvestd.control.ops import OpsPlanner

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

NEAREST_ENTRY = 0.05  # m: the fallback's entries lie at least this far back on the approach axis
_FALLBACK_PICKS = 6  # pick poses (yaws or ways up apart) the fallback tries at most
_FALLBACK_MOVES = 120  # moves a fallback's sampled way out checks at most
_FENCE_HEIGHT = 1.0  # m above the pick point up to which a fence of stems must close the truss in ...
_FENCE_STEP = 0.02  # m: ... checked at heights this far apart


@dataclass(frozen=True)
class _WayOutStart:
    """Where the fallback's route to the place pose starts: up by `lift` from the pick pose, then straight
    out to `exit` (None: not out), at configuration q."""

    lift: float
    exit: FloatArray | None
    q: FloatArray


def sampling_fallback(
    planner: OpsPlanner,
    pick: FloatArray,
    yaws: FloatArray,
    owner: NDArray[np.int_],
    at_pick: BoolArray,
    ups: tuple[bool, ...],
    q_init: FloatArray,
    place: FloatArray,
    obstacles: StemObstacles,
    sweeps: Sweeps,
    exits: WaysOut,
) -> tuple[PickCandidate, tuple[Waypoint, ...], FloatArray] | Rejection:
    """The sampling fallback over the same model, within `planner.fallback_moves` move checks: the best-scoring
    pick poses at every yaw the arm reaches (either way up; those with a way out of W_C's first), each
    entered straight along its axis from as little as `NEAREST_ENTRY` back (the gripper's sweep
    clear), reached from the start by any search, and left the way W_C found (where it found one) or
    with the truss held by a sampled joint-space route to the place pose. Refused at once where the
    model's stems fence the truss in at every height it can be lifted to."""
    p = planner.params
    started = time.perf_counter()
    heights = pick[2] - p.sweep.truss_top + np.arange(-p.sweep.truss_bottom, _FENCE_HEIGHT, _FENCE_STEP)
    fenced = fence(obstacles.stems, pick, p.sweep.truss_radius, heights, p.transfer_radius)
    if fenced is not None:
        chain = "-".join(map(str, fenced))
        return Rejection(
            Filter.W_C, Reason.FENCED_IN, f"the truss is fenced in by stems {chain} at every height it can reach"
        )
    rows = [(j, up) for j in range(len(yaws)) for k, up in enumerate(ups) if at_pick[j, k]]
    if not rows:
        return Rejection(Filter.FALLBACK, Reason.NO_IK_AT_PICK, "sampled fallback: no pick pose within reach")
    poses = np.array([approach_poses(pick, yaws[j], up) for j, up in rows])
    solutions = [planner.poses.within_margin(q) for q in planner.kinematics.ik_batch(poses, q_init)]
    which = np.concatenate([np.full(len(q), i) for i, q in enumerate(solutions)] + [[]]).astype(int)
    q_all = np.concatenate([*solutions, np.zeros((0, 6))])
    good = planner.poses.conditioned(q_all)
    frames = planner.kinematics.frame_poses_batch(q_all[good])
    arm = planner.capsules.clearances(frames, obstacles, False, p.arm_clearance).min(axis=1) >= p.arm_clearance
    which, q_all = which[good][arm], q_all[good][arm]
    if not len(q_all):
        detail = "sampled fallback: the arm would touch a stem at every pick pose within reach"
        return Rejection(Filter.FALLBACK, Reason.ARM_TOUCHES_STEM, detail)
    scores = planner.poses.scores(q_init, q_all)
    with_exit = np.array([not np.isnan(exits.lift[rows[w][0]]) for w in which], dtype=bool)
    order = np.lexsort((-scores, ~with_exit))  # W_C's ways out first, each by score
    scene = planner.free_space.around(pick, obstacles)
    from_start = planner.free_space.from_start(scene, q_init)
    tried: list[tuple[float, bool]] = []
    poses_tried: list[tuple[PickCandidate, int]] = []  # with its yaw sample's index
    for i in order:
        j, up = rows[which[i]]
        theta = float(yaws[j])
        if any(u == up and abs(theta - t) < ALTERNATIVE_YAW_GAP for t, u in tried):
            continue
        if len(tried) >= _FALLBACK_PICKS:
            break
        tried.append((theta, up))
        candidate = PickCandidate(int(owner[j]), theta, 0.0, tuple(q_all[i].tolist()), float(scores[i]), up)
        poses_tried.append((candidate, j))
    # Near entries and W_C's way out, straight moves inside the plant, for every pose, on half the moves;
    # then the sampled ways out on what is left.
    total = planner.config.planner.fallback_moves
    budget = MoveBudget(total // 2)
    try:
        for candidate, j in poses_tried:
            if np.isnan(exits.lift[j]):
                continue
            lifted = dataclasses.replace(
                candidate, lift=float(exits.lift[j]), exit_direction=tuple(exits.direction[j].tolist())
            )
            straight = planner.path(pick, lifted, q_init, place, obstacles, Search.SAMPLED, budget, NEAREST_ENTRY)
            if not isinstance(straight, Rejection):
                return (lifted, *straight)
    except OutOfMoves:
        pass
    budget = MoveBudget(total - (total // 2 - budget.moves))
    try:
        for candidate, _ in poses_tried:
            found = _sampled_path(planner, pick, candidate, q_init, place, from_start, scene, sweeps, budget)
            if found is not None:
                return (candidate, *found)
    except OutOfMoves:
        pass
    elapsed = 1000.0 * (time.perf_counter() - started)
    detail = f"sampled fallback: no way in and out found for {len(tried)} pick poses in {elapsed:.0f} ms"
    return Rejection(Filter.FALLBACK, Reason.NO_FREE_WAY, detail)


def _sampled_path(
    planner: OpsPlanner,
    pick: FloatArray,
    candidate: PickCandidate,
    q_init: FloatArray,
    place: FloatArray,
    from_start: Surroundings,
    scene: Surroundings,
    sweeps: Sweeps,
    budget: MoveBudget,
) -> tuple[tuple[Waypoint, ...], FloatArray] | None:
    """The fallback's waypoints for one pick pose, or None (`OutOfMoves` once `budget` is spent)."""
    p = planner.params
    theta, up, q_pick = candidate.theta, candidate.y_up, np.array(candidate.q)
    back = body_direction(theta)
    longest = float(planner.poses.back_distance(pick, back[None, :2], p.entry_distance)[0])

    def entries() -> Iterator[FloatArray]:
        for point, q_entry in planner.poses.on_line(pick, theta, up, back, q_pick, NEAREST_ENTRY, longest):
            distance = float(np.linalg.norm(point - pick))
            if sweeps.entry_clearance(np.array([theta]), np.array([distance]))[0][0] < p.sweep.gripper_clearance:
                continue
            frames = planner.kinematics.frame_poses(q_entry)
            if planner.capsules.clearances(frames, scene.obstacles, False, p.arm_clearance).min() < p.arm_clearance:
                continue
            yield q_entry

    entry = first_routed(
        entries(),
        lambda q, search: planner.free_space.transfer(q_init, q, False, from_start, True, search, budget),
        Search.SAMPLED,
    )
    if entry is None:
        return None
    q_entry, approach = entry
    at_pick = float(planner.capsules.clearances(planner.kinematics.frame_poses(q_pick), scene.obstacles, True).min())
    carry = dataclasses.replace(scene, clearance=min(scene.clearance, max(0.0, 0.5 * at_pick)))
    q_place = planner.poses.place_configuration(place, q_pick)
    free = planner.free_space.move_check(True, carry, budget)

    m = p.joint_margin
    lower, upper = planner.kinematics.lower + m, planner.kinematics.upper - m

    def starts() -> Iterator[_WayOutStart]:
        """Where a route to q_place may start, the easiest first: out of the plant from the highest free
        lift straight up (above stems that converge below the truss the way is open), back along the
        approach axis as far as the arm's branch goes; that lift itself; the pick configuration."""
        for lift in sweeps.free_lifts(theta)[::-1]:
            raised = pick + np.array([0.0, 0.0, lift])
            q_lift = planner.poses.on_branch(raised, theta, up, q_pick)
            if q_lift is None or not planner.poses.arm_clear_holding(q_lift, scene.obstacles):
                continue
            longest = float(planner.poses.back_distance(raised, back[None, :2], p.exit_distance)[0])
            for point, q_exit in reversed(list(planner.poses.on_line(raised, theta, up, back, q_lift, 0.0, longest))):
                distance = float(np.linalg.norm(point - raised))
                out = sweeps.exits(np.array([theta]), np.array([distance]), lifts=np.array([lift]))
                carried = distance > 0.0 and not np.isnan(out.lift[0])
                if carried and planner.poses.arm_clear_holding(q_exit, scene.obstacles):
                    yield _WayOutStart(float(lift), point, q_exit)
                    break
            yield _WayOutStart(float(lift), None, q_lift)
            break
        yield _WayOutStart(0.0, None, q_pick)

    def way_out() -> tuple[_WayOutStart, list[FloatArray]] | None:
        """The first start with a direct free move to q_place, else the first a sampled route leaves from."""
        tried = list(starts())
        for start in tried:
            if free(start.q, q_place):
                return start, []
        for start in tried:
            route = sampled_route(start.q, q_place, free, lower, upper, _FALLBACK_MOVES)
            if route is not None:
                return start, route
        return None

    found = way_out()
    if found is None:
        return None
    start, out = found

    points = [planner.poses.joint_waypoint("transfer", Phase.APPROACH, q, False, False) for q in approach]
    points.append(planner.poses.joint_waypoint("entry", Phase.APPROACH, q_entry, False, False))
    points.append(Waypoint("pick", Phase.APPROACH, as_point(pick), theta, False, True, y_up=up))
    # From the pick configuration itself, exactly: the controller converges onto the pick pose, not onto
    # q_pick's joints (the yaw is its free task), and the checked moves start from there.
    if start.lift > 0.0:  # straight up, as `Sweeps.free_lifts` checked
        raised = pick + np.array([0.0, 0.0, start.lift])
        points.append(Waypoint("lift", Phase.RETRACT, as_point(raised), theta, True, True, y_up=up))
    if start.exit is not None:  # straight out, as `Sweeps.exits` checked
        points.append(Waypoint("exit", Phase.RETRACT, as_point(start.exit), theta, True, True, y_up=up))
    points.append(planner.poses.joint_waypoint("exit", Phase.RETRACT, start.q, True, True))
    points.extend(planner.poses.joint_waypoint("exit", Phase.RETRACT, q, True, False) for q in out)
    points.append(planner.poses.joint_waypoint("place", Phase.PLACE, q_place, True, True))
    return tuple(points), q_place
