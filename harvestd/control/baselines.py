"""The sampling-based baselines of Table 1: a whole pick planned by OMPL in joint space.

A pick is three joint-space queries over the same stem model and collision geometry as OPS, to the
same configurations: the approach `q_init -> q_pick` (gripper, wrist and forearm capsules), then,
with the truss held under the TCP, the retract `q_pick -> q_exit` (OPS's exit waypoint) and the way
to the bin `q_exit -> q_place`. Each is planned by RRT-Connect, AORRTC (standing for the paper's
RRT*-connect) or PRM* (standing for Lazy-PRM*, which the OMPL wheel does not bind), simplified,
then timed under the servo stream's speed, acceleration and jerk limits with blends through the
via points (`time_parameterization`), the cut dwell between approach and retract: the same
trajectory format, phases and limits as OPS's rollout, so cycle times compare fairly.

A configuration is free when it keeps `planner.baseline_clearance` from the modelled stems, except
where a leg's own end (the pick pose, with the truss right beside its stem) keeps less: that leg
then plans with half the end's clearance as its margin.

OMPL's `solve()` holds the GIL for its whole run and its seed can be set once per process, so a
pick runs in a fresh process forked from a preloaded server (`BaselinePool`): the caller's threads
keep running, and the same seed gives the same plan whichever worker runs it.
"""

from __future__ import annotations

import multiprocessing
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from harvestd.config import Config
from harvestd.control.collision import RobotCapsules, StemObstacles, clearance
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimits
from harvestd.control.ompl_legs import BASELINES, BaselineName, LegResult, plan_leg, seed_process
from harvestd.control.ops import OpsPlan
from harvestd.control.swept_check import SweptCheck, lever_arms
from harvestd.control.time_parameterization import Dwell, Move, TimedTrajectory, TrajectoryError, time_parameterize
from harvestd.control.transforms import approach_pose
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]

DT = 0.008  # s: the servo period every trajectory is sampled at


@dataclass(frozen=True)
class PickGoals:
    """The configurations a pick passes through (the same ones OPS chose)."""

    q_init: tuple[float, ...]
    q_pick: tuple[float, ...]
    q_exit: tuple[float, ...]
    q_place: tuple[float, ...]


def goals_from_ops(plan: OpsPlan, kinematics: ArmKinematics) -> PickGoals | None:
    """The configurations of OPS's plan: q_pick = q*, q_exit at its exit waypoint (the IK solution
    nearest q*), q_place; None when OPS refused (then the baselines have no goal and refuse too)."""
    if not plan.ok or plan.chosen is None or plan.q_place is None:
        return None
    exit_point = next(w for w in plan.waypoints if w.name == "exit")
    solutions = kinematics.ik(approach_pose(exit_point.position, exit_point.theta), plan.chosen.q)
    if not len(solutions):
        return None
    return PickGoals(plan.q_init, plan.chosen.q, tuple(float(v) for v in solutions[0]), plan.q_place)


@dataclass(frozen=True)
class BaselineQuery:
    """Everything a worker process needs, as plain picklable data."""

    planner: BaselineName
    stems: tuple[StemCurve, ...]
    goals: PickGoals
    config: Config
    seed: int


@dataclass(frozen=True)
class BaselinePlan:
    planner: str
    ok: bool
    reason: str | None
    plan_time_s: float  # the three queries, their simplification and the timing, in the worker
    nodes: int  # summed over the three queries
    trajectory: TimedTrajectory | None
    legs: tuple[LegResult, ...] = field(default=())

    @property
    def cycle_time_s(self) -> float:
        return self.trajectory.duration_s + self.plan_time_s if self.trajectory is not None else float("nan")


@dataclass(frozen=True)
class _Leg:
    name: str
    start: FloatArray
    goal: FloatArray
    holding_truss: bool


def plan_pick(query: BaselineQuery) -> BaselinePlan:
    """Plan the whole pick in this process (which must not have sampled with OMPL before)."""
    if query.planner not in BASELINES:
        raise ValueError(f"unknown baseline planner {query.planner!r}; expected one of {', '.join(BASELINES)}")
    seed_process(query.seed)
    started = time.perf_counter()
    config = query.config
    kinematics = ArmKinematics.from_config(config)
    capsules = RobotCapsules.from_tool_config(config.tool)
    obstacles = StemObstacles(query.stems)
    levers = tuple(lever_arms(kinematics.dh.a, kinematics.dh.d, config.tool.length))
    planner_config = config.planner
    goals = query.goals

    def clearance_of(holding_truss: bool):
        return lambda q: clearance(kinematics, q, obstacles, capsules, holding_truss)

    legs = (
        _Leg("approach", np.array(goals.q_init), np.array(goals.q_pick), False),
        _Leg("retract", np.array(goals.q_pick), np.array(goals.q_exit), True),
        _Leg("place", np.array(goals.q_exit), np.array(goals.q_place), True),
    )
    checks: dict[str, SweptCheck] = {}
    results: list[LegResult] = []
    for leg in legs:
        clearance_fn = clearance_of(leg.holding_truss)
        ends = clearance_fn(np.stack([leg.start, leg.goal]))
        margin = min(planner_config.baseline_clearance, 0.5 * float(ends.min()))
        check = SweptCheck(clearance_fn, levers, max(margin, 0.0), planner_config.baseline_check_step)
        checks[leg.name] = check
        result = plan_leg(
            query.planner,
            leg.start,
            leg.goal,
            check,
            kinematics.lower,
            kinematics.upper,
            planner_config.baseline_timeout_s,
            planner_config.baseline_optimize_s,
            planner_config.baseline_simplify_s,
        )
        results.append(result)
        if not result.ok:
            return BaselinePlan(
                query.planner,
                False,
                f"{leg.name}: {result.reason}",
                time.perf_counter() - started,
                sum(r.nodes for r in results),
                None,
                tuple(results),
            )

    approach, retract, place = (r.path for r in results)
    assert approach is not None and retract is not None and place is not None
    program: list[Move | Dwell] = [
        Move(approach, ("approach",) * (len(approach) - 1)),
        Dwell("cut", config.tool.cut_dwell_s),
        Move(
            np.concatenate([retract, place[1:]]),
            ("retract",) * (len(retract) - 1) + ("place",) * (len(place) - 1),
        ),
    ]
    phase_check = {"approach": checks["approach"], "retract": checks["retract"], "place": checks["place"]}
    try:
        trajectory = time_parameterize(
            program,
            JointLimits.from_arm_config(config.arm),
            DT,
            planner_config.baseline_blend_radius,
            lambda q, phase: phase_check[phase].polyline_is_free(q),
        )
    except TrajectoryError as exc:
        return BaselinePlan(
            query.planner, False, f"timing: {exc}", time.perf_counter() - started, 0, None, tuple(results)
        )
    return BaselinePlan(
        query.planner,
        True,
        None,
        time.perf_counter() - started,
        sum(r.nodes for r in results),
        trajectory,
        tuple(results),
    )


class BaselinePool:
    """Worker processes for `plan_pick`: each pick in a fresh fork of a server that has the imports loaded."""

    def __init__(self, workers: int) -> None:
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload([__name__])
        self._executor = ProcessPoolExecutor(max_workers=workers, mp_context=context, max_tasks_per_child=1)

    def submit(self, query: BaselineQuery) -> Future[BaselinePlan]:
        return self._executor.submit(plan_pick, query)

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> BaselinePool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def plan_pick_in_worker(query: BaselineQuery) -> BaselinePlan:
    """One pick in a worker process: the caller's GIL stays free while OMPL searches."""
    with BaselinePool(1) as pool:
        return pool.submit(query).result()
