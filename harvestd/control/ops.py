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
   tucked up, a sampled route: `_transfer`), tried across the best candidates before a costlier one,
   within `planner.search_moves` move checks.
7. Where that finds nothing, a sampling fallback over the same model (`_fallback`, within
   `planner.fallback_moves`), unless the model's stems fence the truss in (`subspaces.fence`).

When nothing is feasible, the plan says which filter removed each sub-space, and what the fallback found.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
import weakref
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.config import Config
from harvestd.control.collision import RobotCapsules, StemObstacles, closest_points_segments
from harvestd.control.joint_routes import lattice_route, sampled_route
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.rejections import Filter, Reason, Rejection
from harvestd.control.subspaces import (
    ExitCheck,
    SweepGeometry,
    Sweeps,
    body_direction,
    divide,
    fence,
    lift_heights,
    stem_bearings,
    yaw_samples,
)
from harvestd.control.swept_check import lever_arms
from harvestd.control.transforms import approach_poses
from harvestd.vision.environment import CropBox, EnvironmentModel, build_environment_model
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
_Option = TypeVar("_Option")

_PLACE_YAWS = np.radians(np.arange(-180.0, 180.0, 15.0))  # candidate approach yaws at the place point
_PLACE_TRIED = 3  # reachable place yaws nearest the outward direction that get a full IK
_ALTERNATIVES = 3  # picks in other sub-spaces (or at other yaws) kept for the rollout to fall back on
_ALTERNATIVE_YAW_GAP = math.radians(7.5)  # a fallback in the chosen pick's sub-space turns at least this far from it
_BRANCH_STEP = 1.5  # rad: a waypoint's configuration this near the pick's is on its IK branch
_TRANSFER_STEP = 0.05  # rad: samples of a joint-space move checked against the row's front
_SINGULAR_AT_ZERO = [2]  # q3 = 0: the stretched elbow (the wrist's, q5 = 0, is crossed: see _on_branch)
_LINE_STEP = 0.1  # m between the entry (exit) distances tried when the furthest is off the branch
_BRANCH_END_TOLERANCE = 0.01  # m: where the branch ends along the approach line, found to within this
_MAX_PATH_TRIES = 12  # candidates whose paths are tried before the planner gives up
_DEEP_OPTIONS = 3  # entries (exits) of a candidate the searches past the straight one are tried on
_FIRST_TRIES = 4  # the best candidates every search is tried on before the others
_DISTINCT_POSTURE = 0.35  # rad: candidates nearer than this in every joint (same sub-space, way up) are one posture
_MOVE_CHECKS = 800  # free-space moves a plan checks at most before it stops searching round blocked ones
# W_C's other ways out: towards the base's axis, turned by these (rad), tried where the approach axis has none.
_EXIT_TURNS = tuple(math.radians(d) for d in (0.0, -30.0, 30.0, -60.0, 60.0, -90.0, 90.0))
_EXIT_DISTINCT = math.radians(10.0)  # a way out this near the approach axis's is the one already tried
_FALLBACK_ENTRY = 0.05  # m: the fallback's entries lie at least this far back on the approach axis
_FALLBACK_PICKS = 6  # pick poses (yaws or ways up apart) the fallback tries at most
_FALLBACK_MOVES = 120  # moves a fallback's sampled way out checks at most
_FENCE_HEIGHT = 1.0  # m above the pick point up to which a fence of stems must close the truss in ...
_FENCE_STEP = 0.02  # m: ... checked at heights this far apart
_CERTIFY_STEP = 0.002  # m of sweep below which a step between free samples is taken as free
_CERTIFY_EXACT = 0.05  # m: clearances up to this above the needed one are computed exactly (they certify steps)
_START_SLACK = 0.001  # m: the start's own volume is free to this much beyond its capsules' surfaces


class Search(IntEnum):
    """The searches for a free joint-space move, cheapest first (`OpsPlanner._transfer`)."""

    STRAIGHT = 0
    GROUPED = 1
    LATTICE = 2
    SAMPLED = 3


class _OutOfMoves(Exception):
    """A search's budget of move checks is spent."""


@dataclass
class _Budget:
    """Move checks a search may still make: effort counted in work, so that a plan does not depend on how
    busy the machine is."""

    moves: int

    def spend(self) -> None:
        if self.moves <= 0:
            raise _OutOfMoves
        self.moves -= 1


@dataclass(frozen=True)
class _WayOutStart:
    """Where the fallback's route to the place pose starts: up by `lift` from the pick pose, then straight
    out to `exit` (None: not out), at configuration q."""

    lift: float
    exit: FloatArray | None
    q: FloatArray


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


class OpsPlanner:
    """The OPS method for one arm and configuration; `plan` is a pure function of its inputs."""

    def __init__(self, config: Config, kinematics: ArmKinematics | None = None) -> None:
        self.config = config
        self.kinematics = kinematics or ArmKinematics.from_config(config)
        self.params = OpsParams.from_config(config)
        self.capsules = RobotCapsules.from_tool_config(config.tool)
        levers = lever_arms(self.kinematics.dh.a, self.kinematics.dh.d, config.tool.length)
        self._levers, self._levers_held = levers, levers + config.tool.truss_bottom
        self._place_cache: dict[tuple[float, float, float], FloatArray] = {}
        # Free-space moves already checked, per stem model (one per plan; the pick point comes with it).
        self._checked_moves: weakref.WeakKeyDictionary[
            StemObstacles, dict[tuple[bytes, bytes, bool, float, bool], bool]
        ] = weakref.WeakKeyDictionary()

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
                pick_point=_vec3(pick),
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

        if (unplaceable := self._unplaceable(place)) is not None:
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
        entry_back = self._back_distance(pick, body_direction(yaws)[:, :2], p.entry_distance)
        entry, entry_tip = np.full(len(yaws), -np.inf), np.full(len(yaws), -np.inf)
        entry[live], entry_tip[live] = sweeps.entry_clearance(yaws[live], entry_back[live])
        enters = (entry >= p.sweep.gripper_clearance) & (entry_tip >= p.sweep.d1)
        exits = self._ways_out(sweeps, pick, yaws, live, owner, enters)
        has_exit = ~np.isnan(exits.lift)
        # Per yaw and way up: the pick pose and the nearest entry, lift and exit reachable.
        reachable_up = at_pick.copy()
        for k, up in enumerate(ups):
            rows = np.flatnonzero(at_pick[:, k] & has_exit & enters)
            reachable_up[:, k] = False
            reachable_up[rows, k] = self._reachable_waypoints(
                pick, yaws[rows], up, exits.lift[rows], exits.direction[rows]
            )
        reachable: BoolArray = np.any(reachable_up, axis=1)

        survivors = [
            (j, up) for j in np.flatnonzero(has_exit & enters) for k, up in enumerate(ups) if reachable_up[j, k]
        ]
        poses = np.array([approach_poses(pick, yaws[j], up) for j, up in survivors]).reshape(-1, 4, 4)
        solutions = [self._within_margin(q) for q in self.kinematics.ik_batch(poses, q0)]
        which = np.concatenate([np.full(len(q), i) for i, q in enumerate(solutions)] + [[]]).astype(int)
        q_all = np.concatenate([*solutions, np.zeros((0, 6))])
        conditioned = self._conditioned(q_all)
        which, q_all = which[conditioned], q_all[conditioned]
        scores = self._scores(q0, q_all)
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
        verdict = self._clear_per_sub_space(candidates, obstacles)
        best = sorted((c for c in verdict.values() if c is not None), key=lambda c: -c.score)
        chosen = best[0] if best else None

        sub_spaces = []
        for i, (sector, yaw) in enumerate(zip(sectors, samples, strict=True)):
            rejection = self._rejection(
                owner == i, live, has_exit, enters, reachable, exits, entry, verdict.get(i) is not None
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
            found = self._fallback(pick, yaws, owner, at_pick, ups, q0, place, obstacles, sweeps, exits)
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
                pick_point=_vec3(pick),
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
            return fall_back(_no_feasible_reason(sub_spaces_t), ())

        failures: dict[tuple[int, float], Rejection] = {}
        clear = {id(c) for c in best}
        ranked = [  # checked, or not yet, by the arm test
            c
            for c in sorted(candidates, key=lambda c: -c.score)
            if (best_in := verdict.get(c.sub_space)) is not None and c.score <= best_in.score
        ]
        tried = self._clear_ones(ranked, clear, obstacles, _MAX_PATH_TRIES)
        # The cheapest search that frees any candidate's moves, over the best few candidates in score order,
        # then over the rest: a lower candidate whose moves are straight is taken before a better one that
        # needs a detour.
        first, rest = tried[:_FIRST_TRIES], tried[_FIRST_TRIES:]
        budget = _Budget(self.config.planner.search_moves)
        for deepest, candidate in ((d, c) for group in (first, rest) for d in Search for c in group):
            try:
                path = self.path(pick, candidate, q0, place, obstacles, deepest, budget)
            except _OutOfMoves:
                failures[(candidate.sub_space, round(math.degrees(candidate.theta)))] = _path_rejection(
                    Reason.OUT_OF_BUDGET, "out of search budget"
                )
                break
            if isinstance(path, Rejection):
                failures[(candidate.sub_space, round(math.degrees(candidate.theta)))] = path
                continue
            rank = ranked.index(candidate)
            waypoints, q_place = path
            alternatives = self._alternatives(candidate, ranked[rank + 1 :], clear, obstacles)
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
        budget: _Budget | None = None,
        nearest_entry: float | None = None,
    ) -> tuple[tuple[Waypoint, ...], FloatArray] | Rejection:
        """The waypoints of a pick candidate and the place configuration, or why there are none.

        Inside the plant the moves are Cartesian: entry -> pick along the approach axis, pick -> lift
        -> exit; each waypoint's IK solution nearest q_pick must lie on q_pick's branch (`_on_branch`)
        and be well conditioned, so the controller can follow the straight lines. Outside, the moves
        are in joint space and free (`_free`: clear of the modelled stems where the camera looked, in
        front of the row elsewhere), straight when they are, else through vias (`_transfer`). The
        entry and the exit are the points on the approach line nearest the pick point (from
        `entry_distance`, `exit_distance`, and the branch's end where it ends before the line does)
        whose joint-space moves are free by the cheapest search that frees any of them: the shortest
        Cartesian moves, which are the slow ones, unless a nearer point needs a longer detour.
        """
        theta, q_pick, up = candidate.theta, np.array(candidate.q), candidate.y_up
        p = self.params
        raised = pick + np.array([0.0, 0.0, candidate.lift])
        box = CropBox.around(pick, self.config.environment)
        scene = _Surroundings(obstacles, self._row_front(pick), box, p.arm_clearance, p.floor_z)
        from_start = self._start_surroundings(scene, q_init)

        def joint_waypoint(name: str, phase: Phase, q: FloatArray, held: bool, stop: bool) -> Waypoint:
            T = self.kinematics.fk(q)
            return Waypoint(name, phase, _vec3(T[:3, 3]), _yaw_of(T), held, stop, tuple(q.tolist()), bool(T[2, 1] > 0))

        # The lift first: it needs no search.
        q_lift = self._on_branch(raised, theta, up, q_pick)
        if q_lift is None:
            return _path_rejection(Reason.OFF_BRANCH, "the lift waypoint is not on the pick configuration's IK branch")
        if candidate.lift > 0.0 and not self._arm_clear_holding(q_lift, obstacles):
            return _path_rejection(Reason.ARM_TOUCHES_STEM, "the arm would touch a stem at the lift waypoint")
        if (unplaceable := self._unplaceable(place)) is not None:
            return unplaceable
        # The exit: the nearest to the pick point with a free way to the place pose (one on the branch is
        # found before the entry's search spends any moves).
        exit_why = _path_rejection(Reason.OFF_BRANCH, "the exit waypoint is not on the pick configuration's IK branch")
        exit_offered = False

        out = candidate.way_out()

        def exits() -> Iterator[tuple[FloatArray, FloatArray, FloatArray]]:
            nonlocal exit_why, exit_offered
            longest = float(self._back_distance(pick, out[None, :2], p.exit_distance)[0])
            points = self._on_line(raised, theta, up, out, q_lift, p.exit_distance, longest)
            if nearest_entry is not None:  # then nearer, furthest first, where the branch ends before
                nearer = self._on_line(raised, theta, up, out, q_lift, nearest_entry, p.exit_distance)
                short = [e for e in nearer if float(np.linalg.norm(e[0] - raised)) < p.exit_distance - 1e-9]
                points = itertools.chain(points, reversed(short))
            for point, q_exit in points:
                if not self._arm_clear_holding(q_exit, obstacles):
                    touch = "the arm would touch a stem at the exit waypoint"
                    exit_why = _path_rejection(Reason.ARM_TOUCHES_STEM, touch)
                    continue
                exit_offered = True
                yield point, q_exit, self._place_configuration(place, q_exit)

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
            longest = float(self._back_distance(pick, back[None, :2], p.entry_distance)[0])
            for point, q_entry in self._on_line(pick, theta, up, back, q_pick, shortest, longest):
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

        entry = _first_routed(
            entries(), lambda q, search: self._transfer(q_init, q, False, from_start, True, search, budget), deepest
        )
        if entry is None:
            return _path_rejection(Reason.NO_FREE_WAY, "no free way from q_init to the entry") if offered else why
        q_entry, approach = entry
        exit_ = _first_routed(
            itertools.chain([first_exit], exit_options),
            lambda e, search: self._transfer(e[1], e[2], True, scene, False, search, budget),
            deepest,
        )
        if exit_ is None:
            if exit_offered:
                return _path_rejection(Reason.NO_FREE_WAY, "no free way from the exit to the place pose")
            return exit_why
        (exit_point, q_exit, q_place), carry = exit_
        points = [joint_waypoint("transfer", Phase.APPROACH, q, False, False) for q in approach]
        points.append(joint_waypoint("entry", Phase.APPROACH, q_entry, False, False))
        points.append(Waypoint("pick", Phase.APPROACH, _vec3(pick), theta, False, True, y_up=up))
        if candidate.lift > 0.0:
            points.append(Waypoint("lift", Phase.RETRACT, _vec3(raised), theta, True, True, y_up=up))  # an exact corner
        # The fallback's exits may end inside the plant: there the checked moves start from q_exit exactly.
        exact = nearest_entry is not None
        points.append(Waypoint("exit", Phase.RETRACT, _vec3(exit_point), theta, True, exact, y_up=up))
        if exact:
            points.append(joint_waypoint("exit", Phase.RETRACT, q_exit, True, True))
        points.extend(joint_waypoint("transfer", Phase.PLACE, q, True, False) for q in carry)
        points.append(joint_waypoint("place", Phase.PLACE, q_place, True, True))
        return tuple(points), q_place

    def _fallback(
        self,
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
        entered straight along its axis from as little as `_FALLBACK_ENTRY` back (the gripper's sweep
        clear), reached from the start by any search, and left the way W_C found (where it found one) or
        with the truss held by a sampled joint-space route to the place pose. Refused at once where the
        model's stems fence the truss in at every height it can be lifted to."""
        p = self.params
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
        solutions = [self._within_margin(q) for q in self.kinematics.ik_batch(poses, q_init)]
        which = np.concatenate([np.full(len(q), i) for i, q in enumerate(solutions)] + [[]]).astype(int)
        q_all = np.concatenate([*solutions, np.zeros((0, 6))])
        good = self._conditioned(q_all)
        frames = self.kinematics.frame_poses_batch(q_all[good])
        arm = self.capsules.clearances(frames, obstacles, False, p.arm_clearance).min(axis=1) >= p.arm_clearance
        which, q_all = which[good][arm], q_all[good][arm]
        if not len(q_all):
            detail = "sampled fallback: the arm would touch a stem at every pick pose within reach"
            return Rejection(Filter.FALLBACK, Reason.ARM_TOUCHES_STEM, detail)
        scores = self._scores(q_init, q_all)
        with_exit = np.array([not np.isnan(exits.lift[rows[w][0]]) for w in which], dtype=bool)
        order = np.lexsort((-scores, ~with_exit))  # W_C's ways out first, each by score
        box = CropBox.around(pick, self.config.environment)
        scene = _Surroundings(obstacles, self._row_front(pick), box, p.arm_clearance, p.floor_z)
        from_start = self._start_surroundings(scene, q_init)
        tried: list[tuple[float, bool]] = []
        poses_tried: list[tuple[PickCandidate, int]] = []  # with its yaw sample's index
        for i in order:
            j, up = rows[which[i]]
            theta = float(yaws[j])
            if any(u == up and abs(theta - t) < _ALTERNATIVE_YAW_GAP for t, u in tried):
                continue
            if len(tried) >= _FALLBACK_PICKS:
                break
            tried.append((theta, up))
            candidate = PickCandidate(int(owner[j]), theta, 0.0, tuple(q_all[i].tolist()), float(scores[i]), up)
            poses_tried.append((candidate, j))
        # Near entries and W_C's way out, straight moves inside the plant, for every pose, on half the moves;
        # then the sampled ways out on what is left.
        total = self.config.planner.fallback_moves
        budget = _Budget(total // 2)
        try:
            for candidate, j in poses_tried:
                if np.isnan(exits.lift[j]):
                    continue
                lifted = dataclasses.replace(
                    candidate, lift=float(exits.lift[j]), exit_direction=tuple(exits.direction[j].tolist())
                )
                straight = self.path(pick, lifted, q_init, place, obstacles, Search.SAMPLED, budget, _FALLBACK_ENTRY)
                if not isinstance(straight, Rejection):
                    return (lifted, *straight)
        except _OutOfMoves:
            pass
        budget = _Budget(total - (total // 2 - budget.moves))
        try:
            for candidate, _ in poses_tried:
                found = self._sampled_path(pick, candidate, q_init, place, from_start, scene, sweeps, budget)
                if found is not None:
                    return (candidate, *found)
        except _OutOfMoves:
            pass
        elapsed = 1000.0 * (time.perf_counter() - started)
        detail = f"sampled fallback: no way in and out found for {len(tried)} pick poses in {elapsed:.0f} ms"
        return Rejection(Filter.FALLBACK, Reason.NO_FREE_WAY, detail)

    def _sampled_path(
        self,
        pick: FloatArray,
        candidate: PickCandidate,
        q_init: FloatArray,
        place: FloatArray,
        from_start: _Surroundings,
        scene: _Surroundings,
        sweeps: Sweeps,
        budget: _Budget,
    ) -> tuple[tuple[Waypoint, ...], FloatArray] | None:
        """The fallback's waypoints for one pick pose, or None (`_OutOfMoves` once `budget` is spent)."""
        p = self.params
        theta, up, q_pick = candidate.theta, candidate.y_up, np.array(candidate.q)
        back = body_direction(theta)
        longest = float(self._back_distance(pick, back[None, :2], p.entry_distance)[0])

        def entries() -> Iterator[FloatArray]:
            for point, q_entry in self._on_line(pick, theta, up, back, q_pick, _FALLBACK_ENTRY, longest):
                distance = float(np.linalg.norm(point - pick))
                if sweeps.entry_clearance(np.array([theta]), np.array([distance]))[0][0] < p.sweep.gripper_clearance:
                    continue
                frames = self.kinematics.frame_poses(q_entry)
                if self.capsules.clearances(frames, scene.obstacles, False, p.arm_clearance).min() < p.arm_clearance:
                    continue
                yield q_entry

        entry = _first_routed(
            entries(),
            lambda q, search: self._transfer(q_init, q, False, from_start, True, search, budget),
            Search.SAMPLED,
        )
        if entry is None:
            return None
        q_entry, approach = entry
        at_pick = float(self.capsules.clearances(self.kinematics.frame_poses(q_pick), scene.obstacles, True).min())
        carry = dataclasses.replace(scene, clearance=min(scene.clearance, max(0.0, 0.5 * at_pick)))
        q_place = self._place_configuration(place, q_pick)
        checked = self._checked_moves.setdefault(scene.obstacles, {})

        def free(x: FloatArray, y: FloatArray) -> bool:
            key = (x.tobytes(), y.tobytes(), True, carry.clearance, False)
            if key not in checked:
                budget.spend()
                checked[key] = self._free(x, y, True, carry)
            return checked[key]

        m = p.joint_margin
        lower, upper = self.kinematics.lower + m, self.kinematics.upper - m

        def starts() -> Iterator[_WayOutStart]:
            """Where a route to q_place may start, the easiest first: out of the plant from the highest free
            lift straight up (above stems that converge below the truss the way is open), back along the
            approach axis as far as the arm's branch goes; that lift itself; the pick configuration."""
            for lift in sweeps.free_lifts(theta)[::-1]:
                raised = pick + np.array([0.0, 0.0, lift])
                q_lift = self._on_branch(raised, theta, up, q_pick)
                if q_lift is None or not self._arm_clear_holding(q_lift, scene.obstacles):
                    continue
                longest = float(self._back_distance(raised, back[None, :2], p.exit_distance)[0])
                for point, q_exit in reversed(list(self._on_line(raised, theta, up, back, q_lift, 0.0, longest))):
                    distance = float(np.linalg.norm(point - raised))
                    out = sweeps.exits(np.array([theta]), np.array([distance]), lifts=np.array([lift]))
                    carried = distance > 0.0 and not np.isnan(out.lift[0])
                    if carried and self._arm_clear_holding(q_exit, scene.obstacles):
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

        def joint_waypoint(name: str, phase: Phase, q: FloatArray, held: bool, stop: bool) -> Waypoint:
            T = self.kinematics.fk(q)
            return Waypoint(name, phase, _vec3(T[:3, 3]), _yaw_of(T), held, stop, tuple(q.tolist()), bool(T[2, 1] > 0))

        points = [joint_waypoint("transfer", Phase.APPROACH, q, False, False) for q in approach]
        points.append(joint_waypoint("entry", Phase.APPROACH, q_entry, False, False))
        points.append(Waypoint("pick", Phase.APPROACH, _vec3(pick), theta, False, True, y_up=up))
        # From the pick configuration itself, exactly: the controller converges onto the pick pose, not onto
        # q_pick's joints (the yaw is its free task), and the checked moves start from there.
        if start.lift > 0.0:  # straight up, as `Sweeps.free_lifts` checked
            raised = pick + np.array([0.0, 0.0, start.lift])
            points.append(Waypoint("lift", Phase.RETRACT, _vec3(raised), theta, True, True, y_up=up))
        if start.exit is not None:  # straight out, as `Sweeps.exits` checked
            points.append(Waypoint("exit", Phase.RETRACT, _vec3(start.exit), theta, True, True, y_up=up))
        points.append(joint_waypoint("exit", Phase.RETRACT, start.q, True, True))
        points.extend(joint_waypoint("exit", Phase.RETRACT, q, True, False) for q in out)
        points.append(joint_waypoint("place", Phase.PLACE, q_place, True, True))
        return tuple(points), q_place

    def _start_surroundings(self, scene: _Surroundings, q_init: FloatArray) -> _Surroundings:
        """`scene` for the moves from `q_init`: the volume the arm fills there is free, behind the row's front
        too, and they may come as near the modelled stems as half the start's clearance."""
        frames = self.kinematics.frame_poses(q_init)
        a, b = self.capsules.segments(frames, False)
        clearance = float(self.capsules.clearances(frames, scene.obstacles, False).min())
        start = (a, b, self.capsules.radii(False))
        return dataclasses.replace(scene, clearance=min(scene.clearance, max(0.0, 0.5 * clearance)), start=start)

    def _row_front(self, pick: FloatArray) -> float:
        """The y that free-space moves keep in front of (above) where the camera did not look: the row's
        front line, `row_front_y`, a fact of the cart's place beside the row (the camera's crop box sees
        only the stems around the pick point)."""
        return self.params.row_front_y

    def _transfer(
        self,
        q_a: FloatArray,
        q_b: FloatArray,
        holding_truss: bool,
        scene: _Surroundings,
        turn_last: bool,
        search: Search | None = None,
        budget: _Budget | None = None,
    ) -> list[FloatArray] | None:
        """Via configurations (possibly none) of a free joint-space move from q_a to q_b (`_free`) found by
        one search (all of them, cheapest first, when `search` is None), or None (`_OutOfMoves` once
        `budget` is spent):

        - `Search.STRAIGHT`: the straight move, if it is free;
        - `Search.GROUPED`: in pieces that move groups of joints one after the other: the base joint on
          its own last (q_b's posture first, at q_a's base angle; `turn_last`) or first, then orders of
          the base, the shoulder and elbow, and the wrist;
        - `Search.LATTICE`: the shortest free route of single group moves through the arm tucked up
          (`joint_routes.lattice_route`);
        - `Search.SAMPLED`: a route of moves of several joints at once (`joint_routes.sampled_route`),
          where the arm must pull in as it turns.

        The plan's move checks are shared (cached per stem model); after `_MOVE_CHECKS` of them only the
        straight and grouped searches still run: the plan has searched long enough, its other candidates' moves are as
        likely blocked."""
        checked = self._checked_moves.setdefault(scene.obstacles, {})

        def free(x: FloatArray, y: FloatArray) -> bool:
            key = (x.tobytes(), y.tobytes(), holding_truss, scene.clearance, scene.start is not None)
            if key not in checked:
                if budget is not None:
                    budget.spend()
                checked[key] = self._free(x, y, holding_truss, scene)
            return checked[key]

        route: list[FloatArray] | None
        for level in Search if search is None else (search,):
            if level is Search.STRAIGHT:
                route = [] if free(q_a, q_b) else None
            elif level is Search.GROUPED:
                route = _grouped_route(q_a, q_b, free, turn_last)
            elif len(checked) >= _MOVE_CHECKS and budget is None:
                return None
            elif level is Search.LATTICE:
                route = lattice_route(q_a, q_b, free)
            else:
                m = self.params.joint_margin
                route = sampled_route(q_a, q_b, free, self.kinematics.lower + m, self.kinematics.upper - m)
            if route is not None:
                return route
        return None

    def _free(self, q_a: FloatArray, q_b: FloatArray, holding_truss: bool, scene: _Surroundings) -> bool:
        """The straight joint-space move, sampled every `_TRANSFER_STEP`, is free: every capsule stays where
        the stems are known, and keeps `arm_clearance` (`scene.clearance`) from the modelled ones, between
        the samples too (`_certified`). Known, in plan view (the
        stems are near vertical): in front of the row (y above `scene.wall`), and behind it over the
        camera's crop box, whose stems the model has. So the part of a capsule behind the row's front
        must lie over the box, or inside the volume the arm filled at the start (`_behind_the_row_known`).
        A capsule may then leave the box towards the base where the box ends less than its radius in front
        of the row (it used to be held inside: each capsule end had to be over the box or a whole radius
        in front of the row), and may not reach
        past the box's sides behind the row (which ends over the box used to)."""
        count = max(2, math.ceil(float(np.max(np.abs(q_b - q_a))) / _TRANSFER_STEP) + 1)
        q = q_a + np.linspace(0.0, 1.0, count)[:, None] * (q_b - q_a)
        frames = self.kinematics.frame_poses_batch(q)
        a, b = self.capsules.segments(frames, holding_truss)
        r = self.capsules.radii(holding_truss)
        if not np.all(_behind_the_row_known(a, b, r, scene)):
            return False
        if float(np.min(np.minimum(a[..., 2], b[..., 2]) - r)) - scene.floor_z < scene.clearance:
            return False
        lo, hi = np.minimum(a[..., :2], b[..., :2]) - r[:, None], np.maximum(a[..., :2], b[..., :2]) + r[:, None]
        box_lo, box_hi = scene.box.lo[:2], scene.box.hi[:2]
        near = np.any(np.all((hi > box_lo) & (lo < box_hi), axis=-1), axis=1)  # a capsule's bounding box meets it
        if not near.any() or not len(scene.obstacles):
            return True
        needed = scene.clearance
        clear = np.full(len(q), np.inf)
        exact = needed + _CERTIFY_EXACT
        clear[near] = self.capsules.clearances(frames[near], scene.obstacles, holding_truss, exact).min(axis=1)
        if clear.min() < needed:
            return False
        return self._certified(q, clear, holding_truss, scene.obstacles, needed)

    def _certified(
        self, q: FloatArray, clear: FloatArray, holding_truss: bool, obstacles: StemObstacles, needed: float
    ) -> bool:
        """Between samples `q` (n, 6) whose clearances `clear` keep `needed`, the straight moves keep it too:
        no capsule point moves more than `sweep` (the joints' lever arms, `swept_check.lever_arms`), so a
        step whose ends keep `needed` with (c_a - needed) + (c_b - needed) >= sweep is free all along; one
        that is not is cut in four, down to steps of `_CERTIFY_STEP` of sweep."""
        levers = self._levers_held if holding_truss else self._levers
        a, b, c_a, c_b = q[:-1], q[1:], clear[:-1], clear[1:]
        fractions = np.arange(1, 4) / 4.0
        while len(a):
            sweep = np.abs(b - a) @ levers
            open_ = ((c_a - needed) + (c_b - needed) < sweep) & (sweep > _CERTIFY_STEP)
            a, b, c_a, c_b = a[open_], b[open_], c_a[open_], c_b[open_]
            if not len(a):
                return True
            inner = a[:, None] + fractions[None, :, None] * (b - a)[:, None]  # (m, 3, 6)
            frames = self.kinematics.frame_poses_batch(inner.reshape(-1, 6))
            exact = needed + _CERTIFY_EXACT
            c_inner = self.capsules.clearances(frames, obstacles, holding_truss, exact).min(axis=1).reshape(-1, 3)
            if c_inner.min() < needed:
                return False
            nodes = np.concatenate((a[:, None], inner, b[:, None]), axis=1)
            values = np.concatenate((c_a[:, None], c_inner, c_b[:, None]), axis=1)
            a, b = nodes[:, :-1].reshape(-1, 6), nodes[:, 1:].reshape(-1, 6)
            c_a, c_b = values[:, :-1].reshape(-1), values[:, 1:].reshape(-1)
        return True

    def _within_margin(self, q: FloatArray) -> FloatArray:
        """The configurations (n, 6) at least `joint_margin` inside every joint limit (the controller may
        not drive a joint further toward a limit it is near)."""
        m = self.params.joint_margin
        inside = np.all((q >= self.kinematics.lower + m) & (q <= self.kinematics.upper - m), axis=1)
        return q[inside]

    def _on_line(
        self,
        start: FloatArray,
        theta: float,
        y_up: bool,
        direction: FloatArray,
        q_ref: FloatArray,
        shortest: float,
        longest: float,
    ) -> Iterator[tuple[FloatArray, FloatArray]]:
        """Points out along the horizontal `direction` from `start`, from `shortest` to `longest` in steps of
        `_LINE_STEP`, whose configuration (the gripper at yaw `theta`) is on q_ref's branch and well
        conditioned, with that configuration. Where the branch ends between two steps (a wrist joint at its
        limit, often), its last point (to within `_BRANCH_END_TOLERANCE`) comes too: the furthest out,
        whose moves in joint space are the easiest."""

        def on_line(distance: float) -> tuple[FloatArray, FloatArray] | None:
            point = start + distance * direction
            q = self._on_branch(point, theta, y_up, q_ref)
            return (point, q) if q is not None and self._conditioned(q[None])[0] else None

        count = max(1, math.ceil((longest - shortest) / _LINE_STEP))
        last = None  # the distance of the last point found on the branch
        for distance in np.linspace(shortest, max(shortest, longest), count + 1):
            found = on_line(float(distance))
            if found is not None:
                last = float(distance)
                yield found
                continue
            if last is None:
                continue
            inside, outside, end = last, float(distance), None
            while outside - inside > _BRANCH_END_TOLERANCE:
                middle = 0.5 * (inside + outside)
                probe = on_line(middle)
                if probe is None:
                    outside = middle
                else:
                    inside, end = middle, probe
            if end is not None:
                yield end
            last = None

    def _conditioned(self, q: FloatArray) -> NDArray[np.bool_]:
        """Per configuration (n, 6): far enough from singularities for the controller's straight moves, the
        5-DOF task's manipulability at least the controller's `singular_threshold` (no damping needed)."""
        frames = self.kinematics.frame_poses_batch(q)
        return task_manipulability(frames, self.kinematics.tool_length) >= self.config.controller.singular_threshold

    def _on_branch(self, point: FloatArray, theta: float, y_up: bool, q_ref: FloatArray) -> FloatArray | None:
        """The IK solution at the horizontal pose at `point` nearest `q_ref`, if it is on q_ref's branch: no
        joint more than `_BRANCH_STEP` away, and the elbow (q3) on the same side of its singularity at
        zero. The wrist singularity (q5 = 0, where q1 - theta changes sign for these horizontal poses)
        lies across many approaches of this arm; refusing to cross it refused a fifth of the greenhouse
        picks, while the damped least squares crosses it slower but without touching a stem (measured
        on 60 scenes), so the ends' conditioning (`_conditioned`) is what is asked."""
        solutions = self._within_margin(self.kinematics.ik(approach_poses(point, theta, y_up), q_ref))
        if not len(solutions):
            return None
        q: FloatArray = solutions[0]
        if float(np.max(np.abs(q - q_ref))) > _BRANCH_STEP or np.any(
            np.sign(q[_SINGULAR_AT_ZERO]) != np.sign(q_ref[_SINGULAR_AT_ZERO])
        ):
            return None
        return q

    def _scores(self, q_init: FloatArray, q: FloatArray) -> FloatArray:
        """Eq. 5 for configurations (n, 6): short joint motion and good manipulability."""
        distance = np.maximum(np.linalg.norm(q - q_init, axis=-1), 1e-6)
        frames = self.kinematics.frame_poses_batch(q.reshape(-1, 6))
        scores: FloatArray = self.params.mu1 / distance + self.params.mu2 * manipulability(
            frames, self.kinematics.tool_length
        )
        return scores

    def _back_distance(self, pick: FloatArray, directions: FloatArray, minimum: float) -> FloatArray:
        """How far out along horizontal `directions` (n, 2) (b(theta) for the entry) the entry or exit
        waypoint lies: at least `minimum`, and further until the line comes within `transfer_radius` of the
        base's z axis (or as near as it comes), up to `max_transfer_distance`. The free-space moves in joint
        space then begin and end well in front of the row, where the camera's crop knows nothing of the
        stems."""
        p = self.params
        b = np.asarray(directions, dtype=float).reshape(-1, 2)
        along = b @ pick[:2]  # s at which the line is nearest the axis is -along
        across2 = float(pick[:2] @ pick[:2]) - along**2
        reach = np.sqrt(np.maximum(p.transfer_radius**2 - across2, 0.0))
        nearest = np.maximum(-along, 0.0)
        s = np.where(across2 <= p.transfer_radius**2, np.maximum(nearest - reach, 0.0), nearest)
        return np.clip(s, minimum, max(minimum, p.max_transfer_distance))

    def _reachable_waypoints(
        self, pick: FloatArray, yaws: FloatArray, y_up: bool, lifts: FloatArray, exit_directions: FloatArray
    ) -> NDArray[np.bool_]:
        """Per yaw (tool y up or down): IK solutions exist at the pick pose, the nearest entry, the lift point
        and the nearest exit (out along `exit_directions` (n, 2))."""
        if not len(yaws):
            return np.zeros(0, dtype=bool)
        p = self.params
        back = body_direction(yaws)  # (n, 3)
        out = np.column_stack((exit_directions, np.zeros(len(yaws))))
        raised = pick + lifts[:, None] * np.array([0.0, 0.0, 1.0])
        points = np.stack(
            (np.broadcast_to(pick, back.shape), pick + p.entry_distance * back, raised, raised + p.exit_distance * out),
            1,
        )
        poses = approach_poses(points, yaws[:, None], y_up)
        reachable: BoolArray = np.all(self.kinematics.reachable(poses), axis=1)
        return reachable

    def _ways_out(
        self,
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
        p = self.params
        back = body_direction(yaws)[:, :2]
        distance = self._back_distance(pick, back, p.exit_distance)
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
            d = self._back_distance(pick, u[None], p.exit_distance)
            found = sweeps.exits(yaws[missing], np.full(len(missing), d[0]), u)
            ok = ~np.isnan(found.lift)
            lift[missing[ok]] = found.lift[ok]
            direction[missing[ok]] = u
            distance[missing[ok]] = d[0]
            best[missing] = np.maximum(best[missing], found.truss_clearance)
            margin[missing] = np.maximum(margin[missing], found.gripper_margin)
        tried = dataclasses.replace(along_axis, truss_clearance=best, gripper_margin=margin)
        return WaysOut(lift, direction, distance, tried)

    def _alternatives(
        self, chosen: PickCandidate, lower: list[PickCandidate], clear: set[int], obstacles: StemObstacles
    ) -> tuple[PickCandidate, ...]:
        """Up to `_ALTERNATIVES` picks for the rollout to fall back on, by score: the best of each other
        feasible sub-space, then other yaws (at least `_ALTERNATIVE_YAW_GAP` from the chosen one) of any
        sub-space whose arm is clear at the pick pose."""
        others = [c for c in lower if id(c) in clear]
        for c in lower:
            if len(others) >= _ALTERNATIVES:
                break
            if (
                id(c) not in clear
                and abs(c.theta - chosen.theta) >= _ALTERNATIVE_YAW_GAP
                and self._arm_clear(c, obstacles)
            ):
                others.append(c)
        return tuple(others[:_ALTERNATIVES])

    def _clear_ones(
        self, ranked: list[PickCandidate], clear: set[int], obstacles: StemObstacles, count: int
    ) -> list[PickCandidate]:
        """The first `count` of `ranked` whose arm is clear of the stems at the pick pose (`clear`: known to
        be), checked a batch at a time, each in another posture than those before it (a joint
        `_DISTINCT_POSTURE` apart, or the other way up, or another sub-space): the moves of a posture next
        to one that has none are as blocked."""
        found: list[PickCandidate] = []
        needed = self.params.arm_clearance
        for start in range(0, len(ranked), count):
            batch = ranked[start : start + count]
            frames = self.kinematics.frame_poses_batch(np.array([c.q for c in batch]))
            free = self.capsules.clearances(frames, obstacles, False, needed).min(axis=1) >= needed
            for c, ok in zip(batch, free, strict=True):
                if (ok or id(c) in clear) and not any(_same_posture(c, f) for f in found):
                    found.append(c)
            if len(found) >= count:
                break
        return found[:count]

    def _arm_clear_holding(self, q: FloatArray, obstacles: StemObstacles) -> bool:
        """The arm's capsules (not the gripper's or the truss's, which W_C's sweeps judge) clear at q."""
        frames = self.kinematics.frame_poses(q)
        needed = self.params.arm_clearance
        return bool(self.capsules.clearances(frames, obstacles, True, needed)[:4].min() >= needed)

    def _arm_clear(self, candidate: PickCandidate, obstacles: StemObstacles) -> bool:
        frames = self.kinematics.frame_poses(np.array(candidate.q))
        needed = self.params.arm_clearance
        return bool(self.capsules.clearances(frames, obstacles, False, needed).min() >= needed)

    def _clear_per_sub_space(
        self, candidates: list[PickCandidate], obstacles: StemObstacles
    ) -> dict[int, PickCandidate | None]:
        """Per sub-space with candidates: its best one whose arm is clear of the stems at the pick pose, or None.

        The arm is checked for each sub-space's candidates in score order, one batch per round, so
        usually each sub-space costs one check.
        """
        pending: dict[int, list[PickCandidate]] = {}
        for c in sorted(candidates, key=lambda c: -c.score):
            pending.setdefault(c.sub_space, []).append(c)
        verdict: dict[int, PickCandidate | None] = {}
        while pending:
            group = [queue[0] for queue in pending.values()]
            frames = self.kinematics.frame_poses_batch(np.array([c.q for c in group]))
            clear = self.capsules.clearances(frames, obstacles, False, self.params.arm_clearance).min(axis=1)
            for c, free in zip(group, clear >= self.params.arm_clearance, strict=True):
                queue = pending[c.sub_space]
                queue.pop(0)
                if free or not queue:
                    verdict[c.sub_space] = c if free else None
                    del pending[c.sub_space]
        return verdict

    def _rejection(
        self,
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
        g = self.params.sweep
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
            lifted = f", lifted up to {max(self.params.lifts) * 1000:.0f} mm" if max(self.params.lifts) > 0 else ""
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

    def _unplaceable(self, place: FloatArray) -> Rejection | None:
        if len(self._place_solutions(_vec3(place))):
            return None
        detail = f"the place point {np.round(place, 3).tolist()} has no reachable horizontal pose"
        return Rejection(Filter.PLACE, Reason.PLACE_UNREACHABLE, detail)

    def place_configuration(self, q_from: ArrayLike) -> FloatArray | None:
        """The place pose's configuration a truss is carried to from `q_from`, None if the place point has none."""
        place = np.asarray(self.params.place_point, dtype=float)
        if self._unplaceable(place) is not None:
            return None
        return self._place_configuration(place, np.asarray(q_from, dtype=float))

    def _place_configuration(self, place: FloatArray, q_pick: FloatArray) -> FloatArray:
        """The best-scoring (eq. 5, from q_pick) horizontal-approach pose at the place point (which has some)."""
        solutions = self._place_solutions(_vec3(place))
        best: FloatArray = solutions[int(np.argmax(self._scores(q_pick, solutions)))]
        return best

    def _place_solutions(self, place: tuple[float, float, float]) -> FloatArray:
        """IK solutions (n, 6) of the horizontal poses at the place point, at the reachable yaws nearest the
        outward direction: the paper's fixed place pose T_p, computed once per place point."""
        if place in self._place_cache:
            return self._place_cache[place]
        point = np.array(place)
        poses = approach_poses(point, _PLACE_YAWS)
        reachable = _PLACE_YAWS[self.kinematics.reachable(poses)]
        outward = math.atan2(point[0], -point[1])
        order = np.argsort(np.abs((reachable - outward + math.pi) % (2 * math.pi) - math.pi))
        ups = (False, True) if self.params.either_way_up else (False,)
        solutions = [
            self.kinematics.ik(approach_poses(point, float(t), up))
            for t in reachable[order[:_PLACE_TRIED]]
            for up in ups
        ]
        self._place_cache[place] = np.concatenate([*solutions, np.zeros((0, 6))])
        return self._place_cache[place]


def manipulability(frames: ArrayLike, tool_length: float) -> FloatArray:
    """sqrt(det(J J^T)) = |det J| of the TCP's geometric Jacobian, from DH frame poses (..., 7, 4, 4)."""
    volume: FloatArray = np.abs(np.linalg.det(_jacobian_columns(frames, tool_length)))
    return volume


def task_manipulability(frames: ArrayLike, tool_length: float) -> FloatArray:
    """sqrt(det(J_d J_d^T)) of the 5-DOF pick task (the TCP position and the two tilts: the Jacobian's first
    five rows), from DH frame poses (..., 7, 4, 4)."""
    columns = _jacobian_columns(frames, tool_length)[..., :5]  # J_d^T: (..., 6, 5)
    gram = np.swapaxes(columns, -1, -2) @ columns
    volume: FloatArray = np.sqrt(np.maximum(np.linalg.det(gram), 0.0))
    return volume


def _jacobian_columns(frames: ArrayLike, tool_length: float) -> FloatArray:
    """The TCP's geometric Jacobian, transposed: (..., 6 joints, 6 rows [linear; angular]).

    Joint i turns about z of DH frame i, whose origin lies on its axis, so J's column i is
    `[z_i × (p_tcp - o_i); z_i]`.
    """
    T = np.asarray(frames, dtype=float)
    z = T[..., 1:, :3, 2]  # (..., 6, 3)
    origin = T[..., 1:, :3, 3]
    tcp = T[..., 6, :3, 3] + tool_length * T[..., 6, :3, 2]
    linear = np.cross(z, tcp[..., None, :] - origin)
    return np.concatenate((linear, z), axis=-1)


@dataclass(frozen=True)
class _Surroundings:
    """What the free-space moves keep clear of: the modelled stems over the camera's crop box (by
    `clearance`), the row's front (`wall`) beyond it."""

    obstacles: StemObstacles
    wall: float
    box: CropBox
    clearance: float
    floor_z: float
    start: tuple[FloatArray, FloatArray, FloatArray] | None = None  # the start's capsules: ends (M, 3) and radii


def _behind_the_row_known(a: FloatArray, b: FloatArray, radius: FloatArray, scene: _Surroundings) -> BoolArray:
    """Per capsule (axis ends a, b (..., M, 3), radii (M,)): its part behind the row's front lies over the
    crop box, or inside the volume the arm filled at the start (`scene.start`), or there is none. The
    part is the stretch of the axis whose discs reach behind the front (y at most `wall` + radius, an
    interval of the segment), grown by the radius. Over the box when its plan-view bounding box, cut at
    the front, is; inside the start's volume when both its ends lie within one start capsule's radius
    less its own of that capsule's axis (a capsule is convex)."""
    limit = scene.wall + radius
    dy = b[..., 1] - a[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        crossing = (limit - a[..., 1]) / dy
    rising, falling = dy > 0.0, dy < 0.0
    t0 = np.where(falling, np.maximum(crossing, 0.0), 0.0)
    t1 = np.where(rising, np.minimum(crossing, 1.0), 1.0)
    level = ~rising & ~falling
    behind = np.where(level, a[..., 1] <= limit, t0 <= t1)
    p0 = a + np.where(level, 0.0, t0)[..., None] * (b - a)
    p1 = a + np.where(level, 1.0, t1)[..., None] * (b - a)
    lo = np.minimum(p0, p1) - radius[:, None]
    hi = np.maximum(p0, p1) + radius[:, None]
    hi[..., 1] = np.minimum(hi[..., 1], scene.wall)
    box_lo, box_hi = scene.box.lo[:2], scene.box.hi[:2]
    known: BoolArray = ~behind | np.all((lo[..., :2] >= box_lo) & (hi[..., :2] <= box_hi), axis=-1)
    if scene.start is not None and not known.all():
        starts, ends, start_radii = scene.start
        d0, _, _ = closest_points_segments(p0[..., None, :], p0[..., None, :], starts, ends)  # (..., M, M0)
        d1, _, _ = closest_points_segments(p1[..., None, :], p1[..., None, :], starts, ends)
        room = start_radii + _START_SLACK - radius[:, None]
        known |= np.any((d0 <= room) & (d1 <= room), axis=-1)
    return known


def _grouped_route(
    q_a: FloatArray, q_b: FloatArray, free: Callable[[FloatArray, FloatArray], bool], turn_last: bool
) -> list[FloatArray] | None:
    """Vias of the first free order of group moves."""
    base, arm, wrist = (0,), (1, 2), (3, 4, 5)
    two = [(arm + wrist, base), (base, arm + wrist)] if turn_last else [(base, arm + wrist), (arm + wrist, base)]
    for order in [*two, (wrist, arm, base), (arm, wrist, base), (base, wrist, arm), (base, arm, wrist)]:
        points, q = [q_a], q_a.copy()
        for group in order:
            q = q.copy()
            q[list(group)] = q_b[list(group)]
            points.append(q)
        if all(free(x, y) for x, y in itertools.pairwise(points)):
            return points[1:-1]
    return None


def _same_posture(a: PickCandidate, b: PickCandidate) -> bool:
    return (
        a.y_up == b.y_up
        and a.sub_space == b.sub_space
        and float(np.max(np.abs(np.subtract(a.q, b.q)))) < _DISTINCT_POSTURE
    )


def _path_rejection(reason: Reason, detail: str) -> Rejection:
    return Rejection(Filter.PATH, reason, detail)


def _first_routed(
    options: Iterable[_Option], route: Callable[[_Option, Search], list[FloatArray] | None], deepest: Search
) -> tuple[_Option, list[FloatArray]] | None:
    """The first of `options` (in their order of preference) with a route by the cheapest search, up to
    `deepest`, that finds one for any of them, and that route: a further entry with a direct move is
    taken before a nearer one that needs the lattice. The options are drawn as the direct search needs
    them."""
    drawn: list[_Option] = []
    for option in options:
        drawn.append(option)
        vias = route(option, Search.STRAIGHT)
        if vias is not None:
            return option, vias
    # The deeper searches only for the nearest two and the furthest (the most tucked): the others lie between.
    deep = drawn if len(drawn) <= _DEEP_OPTIONS else [*drawn[: _DEEP_OPTIONS - 1], drawn[-1]]
    for search in (s for s in Search if Search.STRAIGHT < s <= deepest):
        for option in deep:
            vias = route(option, search)
            if vias is not None:
                return option, vias
    return None


def _no_feasible_reason(sub_spaces: tuple[SubSpace, ...]) -> str:
    parts = "; ".join(
        f"sub-space {s.index} [{math.degrees(s.theta_range[0]):.0f}, {math.degrees(s.theta_range[1]):.0f}] deg: "
        f"{s.rejection}"
        for s in sub_spaces
    )
    return f"no feasible sub-space ({parts})"


def _yaw_of(T: FloatArray) -> float:
    """The approach yaw of a pose whose tool z is horizontal."""
    a = T[:3, 2]
    return math.atan2(a[0], -a[1])


def _vec3(v: ArrayLike) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float)
    return (float(a[0]), float(a[1]), float(a[2]))


def _replace(plan: OpsPlan, **changes: Any) -> OpsPlan:
    return dataclasses.replace(plan, **changes)
