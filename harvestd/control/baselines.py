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
then plans with half the end's clearance as its margin, and checks motions finely enough that no
configuration between checked ones comes nearer the model than zero.

OMPL's `solve()` holds the GIL for its whole run and its seed can be set once per process, so a
pick runs in a fresh process forked from a preloaded server (`BaselinePool`): the caller's threads
keep running, the same seed gives the same plan whichever worker runs it, and a planner stuck in
native code (AORRTC's improvement phase was seen to hang in OMPL 2.0.1) can be killed.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.config import Config
from harvestd.control.collision import RobotCapsules, StemObstacles, clearance
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimits
from harvestd.control.ompl_legs import BASELINES, BaselineName, LegResult, plan_leg, seed_process
from harvestd.control.ops import OpsPlan, OpsPlanner
from harvestd.control.swept_check import SweptCheck, lever_arms
from harvestd.control.time_parameterization import Dwell, Move, TimedTrajectory, TrajectoryError, time_parameterize
from harvestd.control.transforms import approach_pose
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]


_FINEST_STEP = 5e-4  # m: the finest motion-check resolution a tight leg gets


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
    plan_cpu_s: float = math.nan  # the same work in CPU time of the worker process (less hit by a busy machine)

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
    started, started_cpu = time.perf_counter(), time.process_time()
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
    paths: dict[str, FloatArray] = {}
    results: list[LegResult] = []

    def failed(reason: str) -> BaselinePlan:
        nodes = sum(r.nodes for r in results)
        elapsed, cpu = time.perf_counter() - started, time.process_time() - started_cpu
        return BaselinePlan(query.planner, False, reason, elapsed, nodes, None, tuple(results), cpu)

    for leg in legs:
        clearance_fn = clearance_of(leg.holding_truss)
        ends = clearance_fn(np.stack([leg.start, leg.goal]))
        margin = max(0.0, min(planner_config.baseline_clearance, 0.5 * float(ends.min())))
        # Certified motions keep more than margin - step / 2: a tight leg checks finer so that stays >= 0.
        step = max(_FINEST_STEP, min(planner_config.baseline_check_step, 2.0 * margin))
        checks[leg.name] = SweptCheck(clearance_fn, levers, margin, step)
        result = plan_leg(
            query.planner,
            leg.start,
            leg.goal,
            checks[leg.name],
            kinematics.lower,
            kinematics.upper,
            planner_config.baseline_timeout_s,
            planner_config.baseline_optimize_s,
            planner_config.baseline_simplify_s,
        )
        results.append(result)
        if result.path is None:
            return failed(f"{leg.name}: {result.reason}")
        paths[leg.name] = result.path

    approach, retract, place = paths["approach"], paths["retract"], paths["place"]
    program: list[Move | Dwell] = [
        Move(approach, ("approach",) * (len(approach) - 1)),
        Dwell("cut", config.tool.cut_dwell_s),
        Move(
            np.concatenate([retract, place[1:]]),
            ("retract",) * (len(retract) - 1) + ("place",) * (len(place) - 1),
        ),
    ]
    # The blends are re-checked at what the planned motions are certified to keep (margin - step / 2:
    # an interval accepted on its free ends may dip by half its sweep), so the polyline itself passes.
    timing_checks = {
        name: dataclasses.replace(check, margin=check.margin - 0.5 * check.step) for name, check in checks.items()
    }
    try:
        trajectory = time_parameterize(
            program,
            JointLimits.for_plans(config),
            1.0 / config.servo.rate_hz,
            planner_config.baseline_blend_radius,
            lambda q, phase: timing_checks[phase].polyline_is_free(q),
        )
    except TrajectoryError as exc:
        return failed(f"timing: {exc}")
    nodes = sum(r.nodes for r in results)
    elapsed, cpu = time.perf_counter() - started, time.process_time() - started_cpu
    return BaselinePlan(query.planner, True, None, elapsed, nodes, trajectory, tuple(results), cpu)


def pick_deadline_s(config: Config) -> float:
    """Wall-clock limit of one pick in a worker: its three queries' budgets, with room for overruns.

    OMPL checks its termination condition between iterations (and AORRTC simplifies each solution to
    the end), so a query may overrun its budget; a pick that overruns all of it five times over is
    taken to be stuck in native code and its process is killed.
    """
    p = config.planner
    return 5.0 * 3 * (p.baseline_timeout_s + p.baseline_optimize_s + p.baseline_simplify_s) + 10.0


class BaselinePool:
    """Runs `plan_pick` for many queries, `workers` at a time, each in a fresh process.

    Processes fork from a server that has this module's imports loaded (fast to start, OMPL unseeded);
    one that outlives `deadline_s` is killed and its pick reported as failed.
    """

    def __init__(self, workers: int, deadline_s: float) -> None:
        self._context = multiprocessing.get_context("forkserver")
        self._context.set_forkserver_preload([__name__])
        self._workers = workers
        self._deadline_s = deadline_s

    def run(self, queries: Sequence[BaselineQuery]) -> Iterator[tuple[int, BaselinePlan]]:
        """(index into `queries`, plan) as each pick finishes."""
        waiting = list(enumerate(queries))[::-1]
        running: dict[Connection, tuple[int, BaselineQuery, BaseProcess, float]] = {}
        try:
            while waiting or running:
                while waiting and len(running) < self._workers:
                    index, query = waiting.pop()
                    receiver, sender = self._context.Pipe(duplex=False)
                    process = self._context.Process(target=_pick_worker, args=(query, sender), daemon=True)
                    process.start()
                    sender.close()
                    running[receiver] = (index, query, process, time.monotonic())
                now = time.monotonic()
                next_deadline = min(started for *_, started in running.values()) + self._deadline_s
                for receiver in wait(list(running), timeout=max(0.0, next_deadline - now)):
                    index, query, process, _ = running.pop(receiver)  # type: ignore[call-overload]
                    try:
                        plan = receiver.recv()
                    except EOFError:
                        plan = _failed(query, f"the worker process died (exit code {process.exitcode})")
                    process.join()
                    receiver.close()
                    yield index, plan
                for receiver, (index, query, process, started) in list(running.items()):
                    if time.monotonic() - started > self._deadline_s:
                        process.kill()
                        process.join()
                        receiver.close()
                        del running[receiver]
                        yield index, _failed(query, f"killed after {self._deadline_s:.0f} s: OMPL did not stop")
        finally:
            for receiver, (_, _, process, _) in running.items():
                process.kill()
                process.join()
                receiver.close()


def _pick_worker(query: BaselineQuery, sender: Connection) -> None:
    sender.send(plan_pick(query))
    sender.close()


def _failed(query: BaselineQuery, reason: str) -> BaselinePlan:
    return BaselinePlan(query.planner, False, reason, math.nan, 0, None)


def plan_pick_in_worker(query: BaselineQuery) -> BaselinePlan:
    """One pick in a worker process: the caller's GIL stays free while OMPL searches."""
    [(_, plan)] = BaselinePool(1, pick_deadline_s(query.config)).run([query])
    return plan


def plan_with_ompl(
    planner: BaselineName,
    cloud: ArrayLike,
    pick_point: ArrayLike,
    q_init: ArrayLike,
    place_point: ArrayLike | None,
    config: Config,
    seed: int = 0,
) -> tuple[OpsPlan, BaselinePlan]:
    """`harvestd plan --planner X`: OPS's stem model and goals, then the pick by `planner` in a worker.

    The baseline's `plan_time_s` includes the environment model and the goal selection it shares with
    OPS (`OpsPlan.environment_time_s`, `OpsPlan.plan_time_s`), as OPS's own plan time does. The OPS
    plan is returned for the plan file's `stems` and `subspace`.
    """
    kinematics = ArmKinematics.from_config(config)
    ops_plan = OpsPlanner(config, kinematics).plan(cloud, pick_point, q_init, place_point)
    goals = goals_from_ops(ops_plan, kinematics)
    if goals is None:
        reason = f"no goal configuration: OPS refused ({ops_plan.reason})"
        shared = ops_plan.environment_time_s + ops_plan.plan_time_s
        return ops_plan, BaselinePlan(planner, False, reason, shared, 0, None)
    plan = plan_pick_in_worker(BaselineQuery(planner, ops_plan.stems, goals, config, seed))
    return ops_plan, with_goal_time(plan, ops_plan)


def with_goal_time(plan: BaselinePlan, ops_plan: OpsPlan, environment: bool = True) -> BaselinePlan:
    """The baseline's plan time plus the goal selection it took from OPS and (`environment`) the
    environment model."""
    shared = ops_plan.plan_time_s + (ops_plan.environment_time_s if environment else 0.0)
    shared_cpu = ops_plan.plan_cpu_s + (ops_plan.environment_cpu_s if environment else 0.0)
    return dataclasses.replace(plan, plan_time_s=plan.plan_time_s + shared, plan_cpu_s=plan.plan_cpu_s + shared_cpu)
