"""The OPS planner (section 1.2-1.3 and the waypoints of section 2): from stems to a pick pose and a path.

Steps, each a typed value:

1. Sub-spaces (eq. 4, `subspaces.divide`): the free approach yaws at the pick height between the
   stems' blocked intervals, within `planner.yaw_range_deg` (all round by default: the arm's reach
   decides).
2. Yaw samples every `planner.yaw_step_deg` in each sub-space; the sweeps test those the arm reaches at
   the pick point with the tool's y axis down, or up (`tool.either_way_up`).
3. `W_C`: a sub-space is removed when for none of its yaws the held truss has a way out: lifted by
   the least of 0, `lift_step`, ... `max_lift` (when stems converge below, as in the paper's Fig. 8)
   and carried out to the exit waypoint along -a(theta) or, where no yaw of the sub-space has that,
   towards the base and turned from it (the gripper keeping its yaw), the truss keeps `d2` from every
   stem tube (or half the clearance it hangs at, if less) and the gripper `arm_clearance`
   (`subspaces.Sweeps`).
4. `W_U`: of the yaws left, a sub-space is removed when for none of them the gripper enters along
   the approach axis (keeping `arm_clearance`, and its tip `d1` at the entry waypoint), the
   closed-form IK has a solution within the joint limits (less `joint_margin_deg`) at the pick pose
   and the waypoints either way up, and the arm at the pick pose (gripper, wrist, forearm) is clear.
5. Eq. 5: every IK solution of every surviving yaw is scored
   `s = mu1 / ||q_init - q|| + mu2 sqrt(det(J J^T))`; the best is q*, `T_d = fk(q*)` (eq. 6).
6. Waypoints (`path`): the entry on the approach line, back from the pick point until the line comes
   within `transfer_radius` of the base's axis (at least `entry_distance`), reached in joint space in
   the configuration on q*'s IK branch; the pick (Cartesian, along the approach axis); the lift, if
   any; the exit out along the way W_C found, at the lift height (likewise); the place pose, the TCP
   at `place_point` with the approach axis horizontal at the reachable yaw that scores best against the
   exit (eq. 5 again), reached in joint space. The joint-space moves are checked free: clear of the
   modelled stems over the camera's crop box and of the floor, in front of the row (`row_front_y`)
   beyond the box, or inside the volume the arm fills at the start; where the straight move is not,
   in pieces found by the cheapest search that finds any (group moves, a lattice through the arm
   tucked up, a sampled route: `FreeSpace.transfer`), tried across the best candidates before a costlier one,
   within `planner.search_moves` move checks.
7. Where that finds nothing, a sampling fallback over the same model (`ops_fallback`, within
   `planner.fallback_moves`), unless the model's stems fence the truss in (`subspaces.fence`).

When nothing is feasible, the plan says which filter removed each sub-space, and what the fallback found.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.config import Config
from harvestd.control.collision import RobotCapsules, StemObstacles
from harvestd.control.free_space import FreeSpace, MoveBudget, OutOfMoves, Search, first_routed
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.ops_fallback import sampling_fallback
from harvestd.control.ops_filters import no_feasible_reason, reachable_waypoints, sub_space_rejection, ways_out
from harvestd.control.ops_types import (
    OpsParams,
    OpsPlan,
    Phase,
    PickCandidate,
    PlanSearch,
    SubSpace,
    Waypoint,
)
from harvestd.control.pick_poses import PickPoses
from harvestd.control.rejections import Filter, Reason, Rejection
from harvestd.control.subspaces import (
    Sweeps,
    body_direction,
    divide,
    stem_bearings,
    yaw_samples,
)
from harvestd.control.transforms import approach_poses, as_point
from harvestd.vision.environment import build_environment_model
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_MAX_PATH_TRIES = 12  # candidates whose paths are tried before the planner gives up
_FIRST_TRIES = 4  # the best candidates every search is tried on before the others


class OpsPlanner:
    """The OPS method for one arm and configuration; `plan` is a pure function of its inputs."""

    def __init__(self, config: Config, kinematics: ArmKinematics | None = None) -> None:
        self.config = config
        self.kinematics = kinematics or ArmKinematics.from_config(config)
        self.params = OpsParams.from_config(config)
        self.capsules = RobotCapsules.from_tool_config(config.tool)
        self.free_space = FreeSpace(config, self.kinematics, self.capsules)
        self.poses = PickPoses(config, self.kinematics, self.capsules, self.params)

    def plan(
        self,
        cloud: ArrayLike,
        pick_point: ArrayLike,
        q_init: ArrayLike,
        place_point: ArrayLike | None = None,
    ) -> OpsPlan:
        """Cloud -> environment model (timed as `environment_time_s`) -> sub-spaces -> pose -> waypoints
        (timed as `plan_time_s`)."""
        start, start_cpu = time.perf_counter(), time.thread_time()
        environment = build_environment_model(
            cloud, pick_point, self.config.environment, self.config.camera.base_from_camera_xyz
        )
        modelled, modelled_cpu = time.perf_counter(), time.thread_time()
        plan = self._plan(environment.stems, pick_point, q_init, place_point)
        return _replace(
            plan,
            plan_time_s=time.perf_counter() - modelled,
            plan_cpu_s=time.thread_time() - modelled_cpu,
            environment=environment,
            environment_time_s=modelled - start,
            environment_cpu_s=modelled_cpu - start_cpu,
        )

    def plan_with_stems(
        self,
        stems: Sequence[StemCurve],
        pick_point: ArrayLike,
        q_init: ArrayLike,
        place_point: ArrayLike | None = None,
    ) -> OpsPlan:
        """The same from a known stem model (e.g. the greenhouse's ground truth)."""
        start, start_cpu = time.perf_counter(), time.thread_time()
        plan = self._plan(tuple(stems), pick_point, q_init, place_point)
        return _replace(plan, plan_time_s=time.perf_counter() - start, plan_cpu_s=time.thread_time() - start_cpu)

    def place_configuration(self, q_from: ArrayLike) -> FloatArray | None:
        """The place pose's configuration a truss is carried to from `q_from`, None if the place point has none."""
        place = np.asarray(self.params.place_point, dtype=float)
        if self.poses.unplaceable(place) is not None:
            return None
        return self.poses.place_configuration(place, np.asarray(q_from, dtype=float))

    # The method

    def _plan(
        self, stems: tuple[StemCurve, ...], pick_point: ArrayLike, q_init: ArrayLike, place_point: ArrayLike | None
    ) -> OpsPlan:
        p = self.params
        pick = np.asarray(pick_point, dtype=float)
        q0 = np.asarray(q_init, dtype=float)
        place = np.asarray(p.place_point if place_point is None else place_point, dtype=float)

        def refuse(
            reason: str, sub_spaces: tuple[SubSpace, ...] = (), rejections: tuple[Rejection, ...] = ()
        ) -> OpsPlan:
            return OpsPlan(
                ok=False,
                reason=reason,
                rejections=rejections,
                pick_point=as_point(pick),
                q_init=tuple(q0.tolist()),
                stems=stems,
                sub_spaces=sub_spaces,
                chosen=None,
                alternatives=(),
                T_pick=None,
                q_place=None,
                waypoints=(),
                plan_time_s=0.0,
            )

        if (unplaceable := self.poses.unplaceable(place)) is not None:
            return refuse(str(unplaceable), rejections=(unplaceable,))
        bearings = stem_bearings(stems, pick, p.sweep.gripper_radius)
        blocking = [b for b in bearings if b.half_width >= math.pi]
        if blocking:
            b = blocking[0]
            blocked = Rejection(
                Filter.SUB_SPACES,
                Reason.NO_APPROACH_YAW,
                f"no sub-space: stem {b.stem} passes {b.distance * 1000:.0f} mm from the pick point, "
                f"within the gripper's reach of it ({(stems[b.stem].radius + p.sweep.gripper_radius) * 1000:.0f} mm)",
            )
            return refuse(str(blocked), rejections=(blocked,))
        sectors = divide(bearings, p.yaw_range)
        if not sectors:
            detail = "no sub-space: the stems block every approach yaw in planner.yaw_range_deg"
            return refuse(detail, rejections=(Rejection(Filter.SUB_SPACES, Reason.NO_APPROACH_YAW, detail),))

        samples = [yaw_samples(s, p.yaw_step) for s in sectors]
        yaws = np.concatenate(samples)
        owner = np.concatenate([np.full(len(y), i) for i, y in enumerate(samples)])
        # The yaws the arm reaches at the pick point, either way up where either will do: the sweeps test
        # only those (the others fall to W_U whatever their way out).
        ups = (False, True) if p.either_way_up else (False,)
        at_pick = np.stack([self.kinematics.reachable(approach_poses(pick, yaws, up)) for up in ups], axis=1)
        live: BoolArray = np.any(at_pick, axis=1)
        sweeps = Sweeps(stems, pick, p.sweep, p.lifts)
        entry_back = self.poses.back_distance(pick, body_direction(yaws)[:, :2], p.entry_distance)
        entry, entry_tip = np.full(len(yaws), -np.inf), np.full(len(yaws), -np.inf)
        entry[live], entry_tip[live] = sweeps.entry_clearance(yaws[live], entry_back[live])
        enters = (entry >= p.sweep.gripper_clearance) & (entry_tip >= p.sweep.d1)
        exits = ways_out(self.params, self.poses, sweeps, pick, yaws, live, owner, enters)
        has_exit = ~np.isnan(exits.lift)
        # Per yaw and way up: the pick pose and the nearest entry, lift and exit reachable.
        reachable_up = at_pick.copy()
        for k, up in enumerate(ups):
            rows = np.flatnonzero(at_pick[:, k] & has_exit & enters)
            reachable_up[:, k] = False
            reachable_up[rows, k] = reachable_waypoints(
                self.kinematics, self.params, pick, yaws[rows], up, exits.lift[rows], exits.direction[rows]
            )
        reachable: BoolArray = np.any(reachable_up, axis=1)

        survivors = [
            (j, up) for j in np.flatnonzero(has_exit & enters) for k, up in enumerate(ups) if reachable_up[j, k]
        ]
        poses = np.array([approach_poses(pick, yaws[j], up) for j, up in survivors]).reshape(-1, 4, 4)
        solutions = [self.poses.within_margin(q) for q in self.kinematics.ik_batch(poses, q0)]
        which = np.concatenate([np.full(len(q), i) for i, q in enumerate(solutions)] + [[]]).astype(int)
        q_all = np.concatenate([*solutions, np.zeros((0, 6))])
        conditioned = self.poses.conditioned(q_all)
        which, q_all = which[conditioned], q_all[conditioned]
        scores = self.poses.scores(q0, q_all)
        candidates = []
        for i, q, score in zip(which, q_all, scores, strict=True):
            j, up = survivors[i]
            candidates.append(
                PickCandidate(
                    int(owner[j]),
                    float(yaws[j]),
                    float(exits.lift[j]),
                    tuple(q.tolist()),
                    float(score),
                    up,
                    (float(exits.direction[j, 0]), float(exits.direction[j, 1])),
                )
            )
        obstacles = StemObstacles(stems)
        verdict = self.poses.clear_per_sub_space(candidates, obstacles)
        best = sorted((c for c in verdict.values() if c is not None), key=lambda c: -c.score)
        chosen = best[0] if best else None

        sub_spaces = []
        for i, (sector, yaw) in enumerate(zip(sectors, samples, strict=True)):
            rejection = sub_space_rejection(
                self.params, owner == i, live, has_exit, enters, reachable, exits, entry, verdict.get(i) is not None
            )
            sub_spaces.append(
                SubSpace(
                    index=i,
                    theta_range=(sector.lo, sector.hi),
                    bounding_stems=(sector.left_stem, sector.right_stem),
                    yaws=tuple(float(t) for t in yaw),
                    rejection=rejection,
                )
            )
        sub_spaces_t = tuple(sub_spaces)

        def fall_back(why: str, failures: tuple[Rejection, ...]) -> OpsPlan:
            """The sampling fallback where the structured search found nothing; refused if it finds nothing."""
            found = sampling_fallback(self, pick, yaws, owner, at_pick, ups, q0, place, obstacles, sweeps, exits)
            if isinstance(found, Rejection):
                return refuse(f"{why}; {found}", sub_spaces_t, (*failures, found))
            candidate, waypoints, q_place = found
            return accept(candidate, waypoints, q_place, (), PlanSearch.SAMPLED)

        def accept(
            candidate: PickCandidate,
            waypoints: tuple[Waypoint, ...],
            q_place: FloatArray,
            alternatives: tuple[PickCandidate, ...],
            search: PlanSearch,
        ) -> OpsPlan:
            return OpsPlan(
                ok=True,
                reason=None,
                pick_point=as_point(pick),
                q_init=tuple(q0.tolist()),
                stems=stems,
                sub_spaces=sub_spaces_t,
                chosen=candidate,
                alternatives=alternatives,
                T_pick=self.kinematics.fk(np.array(candidate.q)),
                q_place=tuple(q_place.tolist()),
                waypoints=waypoints,
                plan_time_s=0.0,
                search=search,
            )

        if chosen is None:
            return fall_back(no_feasible_reason(sub_spaces_t), ())

        failures: dict[tuple[int, float], Rejection] = {}
        clear = {id(c) for c in best}
        ranked = [  # checked, or not yet, by the arm test
            c
            for c in sorted(candidates, key=lambda c: -c.score)
            if (best_in := verdict.get(c.sub_space)) is not None and c.score <= best_in.score
        ]
        tried = self.poses.clear_ones(ranked, clear, obstacles, _MAX_PATH_TRIES)
        # The cheapest search that frees any candidate's moves, over the best few candidates in score order,
        # then over the rest: a lower candidate whose moves are straight is taken before a better one that
        # needs a detour.
        first, rest = tried[:_FIRST_TRIES], tried[_FIRST_TRIES:]
        budget = MoveBudget(self.config.planner.search_moves)
        for deepest, candidate in ((d, c) for group in (first, rest) for d in Search for c in group):
            try:
                path = self.path(pick, candidate, q0, place, obstacles, deepest, budget)
            except OutOfMoves:
                failures[(candidate.sub_space, round(math.degrees(candidate.theta)))] = _path_rejection(
                    Reason.OUT_OF_BUDGET, "out of search budget"
                )
                break
            if isinstance(path, Rejection):
                failures[(candidate.sub_space, round(math.degrees(candidate.theta)))] = path
                continue
            rank = ranked.index(candidate)
            waypoints, q_place = path
            alternatives = self.poses.alternatives(candidate, ranked[rank + 1 :], clear, obstacles)
            return accept(candidate, waypoints, q_place, alternatives, PlanSearch.STRUCTURED)
        described = "; ".join(f"sub-space {i} at {deg} deg: {why}" for (i, deg), why in failures.items())
        return fall_back("no path: " + described, tuple(failures.values()))

    def path(
        self,
        pick: FloatArray,
        candidate: PickCandidate,
        q_init: FloatArray,
        place: FloatArray,
        obstacles: StemObstacles,
        deepest: Search = Search.SAMPLED,
        budget: MoveBudget | None = None,
        nearest_entry: float | None = None,
    ) -> tuple[tuple[Waypoint, ...], FloatArray] | Rejection:
        """The waypoints of a pick candidate and the place configuration, or why there are none.

        Inside the plant the moves are Cartesian: entry -> pick along the approach axis, pick -> lift
        -> exit; each waypoint's IK solution nearest q_pick must lie on q_pick's branch (`PickPoses.on_branch`)
        and be well conditioned, so the controller can follow the straight lines. Outside, the moves
        are in joint space and free (`FreeSpace.is_free`: clear of the modelled stems where the camera looked, in
        front of the row elsewhere), straight when they are, else through vias (`FreeSpace.transfer`). The
        entry and the exit are the points on the approach line nearest the pick point (from
        `entry_distance`, `exit_distance`, and the branch's end where it ends before the line does)
        whose joint-space moves are free by the cheapest search that frees any of them: the shortest
        Cartesian moves, which are the slow ones, unless a nearer point needs a longer detour.
        """
        theta, q_pick, up = candidate.theta, np.array(candidate.q), candidate.y_up
        p = self.params
        raised = pick + np.array([0.0, 0.0, candidate.lift])
        scene = self.free_space.around(pick, obstacles)
        from_start = self.free_space.from_start(scene, q_init)

        # The lift first: it needs no search.
        q_lift = self.poses.on_branch(raised, theta, up, q_pick)
        if q_lift is None:
            return _path_rejection(Reason.OFF_BRANCH, "the lift waypoint is not on the pick configuration's IK branch")
        if candidate.lift > 0.0 and not self.poses.arm_clear_holding(q_lift, obstacles):
            return _path_rejection(Reason.ARM_TOUCHES_STEM, "the arm would touch a stem at the lift waypoint")
        if (unplaceable := self.poses.unplaceable(place)) is not None:
            return unplaceable
        # The exit: the nearest to the pick point with a free way to the place pose (one on the branch is
        # found before the entry's search spends any moves).
        exit_why = _path_rejection(Reason.OFF_BRANCH, "the exit waypoint is not on the pick configuration's IK branch")
        exit_offered = False

        out = candidate.way_out()

        def exits() -> Iterator[tuple[FloatArray, FloatArray, FloatArray]]:
            nonlocal exit_why, exit_offered
            longest = float(self.poses.back_distance(pick, out[None, :2], p.exit_distance)[0])
            points = self.poses.on_line(raised, theta, up, out, q_lift, p.exit_distance, longest)
            if nearest_entry is not None:  # then nearer, furthest first, where the branch ends before
                nearer = self.poses.on_line(raised, theta, up, out, q_lift, nearest_entry, p.exit_distance)
                short = [e for e in nearer if float(np.linalg.norm(e[0] - raised)) < p.exit_distance - 1e-9]
                points = itertools.chain(points, reversed(short))
            for point, q_exit in points:
                if not self.poses.arm_clear_holding(q_exit, obstacles):
                    touch = "the arm would touch a stem at the exit waypoint"
                    exit_why = _path_rejection(Reason.ARM_TOUCHES_STEM, touch)
                    continue
                exit_offered = True
                yield point, q_exit, self.poses.place_configuration(place, q_exit)

        exit_options = exits()
        first_exit = next(exit_options, None)
        if first_exit is None:
            return exit_why
        # The entry: the nearest to the pick point (the shortest straight move) with a free way from q_init.
        why = _path_rejection(Reason.OFF_BRANCH, "the entry waypoint is not on the pick configuration's IK branch")
        offered = False
        back = body_direction(theta)

        # `nearest_entry` (the fallback's) brings the entry nearer than `entry_distance`, where the gripper's
        # straight way in is clear (less than d1 from a stem, its tip keeps `arm_clearance` there), and the
        # exit nearer than `exit_distance` where the arm cannot go as far back (W_C carried the truss further).
        shortest = p.entry_distance if nearest_entry is None else nearest_entry
        tip_clearance = p.sweep.d1 if nearest_entry is None else p.arm_clearance

        def entries() -> Iterator[FloatArray]:
            nonlocal why, offered
            longest = float(self.poses.back_distance(pick, back[None, :2], p.entry_distance)[0])
            for point, q_entry in self.poses.on_line(pick, theta, up, back, q_pick, shortest, longest):
                tip = obstacles.nearest_stem_point(point)
                if nearest_entry is not None:  # the sub-space's test of the way in held from further back
                    swept = obstacles.capsule_clearance(
                        pick, point + p.sweep.tool_length * back, p.sweep.gripper_radius
                    )
                    if float(swept) < p.sweep.gripper_clearance:
                        why = _path_rejection(
                            Reason.GRIPPER_SWEEP_TOUCHES,
                            "the gripper's straight way in from the entry waypoint would touch a stem",
                        )
                        continue
                if tip is not None and tip.clearance - p.sweep.gripper_radius < tip_clearance:
                    why = _path_rejection(
                        Reason.TIP_NEAR_STEM,
                        f"the tool tip at the entry waypoint would be nearer than d1 = {p.sweep.d1 * 1000:.0f} mm",
                    )
                    continue
                frames = self.kinematics.frame_poses(q_entry)
                if self.capsules.clearances(frames, obstacles, False, p.arm_clearance).min() < p.arm_clearance:
                    why = _path_rejection(Reason.ARM_TOUCHES_STEM, "the arm would touch a stem at the entry waypoint")
                    continue
                offered = True
                yield q_entry

        entry = first_routed(
            entries(),
            lambda q, search: self.free_space.transfer(q_init, q, False, from_start, True, search, budget),
            deepest,
        )
        if entry is None:
            return _path_rejection(Reason.NO_FREE_WAY, "no free way from q_init to the entry") if offered else why
        q_entry, approach = entry
        exit_ = first_routed(
            itertools.chain([first_exit], exit_options),
            lambda e, search: self.free_space.transfer(e[1], e[2], True, scene, False, search, budget),
            deepest,
        )
        if exit_ is None:
            if exit_offered:
                return _path_rejection(Reason.NO_FREE_WAY, "no free way from the exit to the place pose")
            return exit_why
        (exit_point, q_exit, q_place), carry = exit_
        points = [self.poses.joint_waypoint("transfer", Phase.APPROACH, q, False, False) for q in approach]
        points.append(self.poses.joint_waypoint("entry", Phase.APPROACH, q_entry, False, False))
        points.append(Waypoint("pick", Phase.APPROACH, as_point(pick), theta, False, True, y_up=up))
        if candidate.lift > 0.0:
            points.append(
                Waypoint("lift", Phase.RETRACT, as_point(raised), theta, True, True, y_up=up)
            )  # an exact corner
        # The fallback's exits may end inside the plant: there the checked moves start from q_exit exactly.
        exact = nearest_entry is not None
        points.append(Waypoint("exit", Phase.RETRACT, as_point(exit_point), theta, True, exact, y_up=up))
        if exact:
            points.append(self.poses.joint_waypoint("exit", Phase.RETRACT, q_exit, True, True))
        points.extend(self.poses.joint_waypoint("transfer", Phase.PLACE, q, True, False) for q in carry)
        points.append(self.poses.joint_waypoint("place", Phase.PLACE, q_place, True, True))
        return tuple(points), q_place


def _path_rejection(reason: Reason, detail: str) -> Rejection:
    return Rejection(Filter.PATH, reason, detail)


def _replace(plan: OpsPlan, **changes: Any) -> OpsPlan:
    return dataclasses.replace(plan, **changes)
