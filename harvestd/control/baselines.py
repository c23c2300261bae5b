"""The sampling-based baselines of Table 1: a whole pick planned by OMPL in joint space, to goals of its own.

A pick is two joint-space queries over the same stem model and collision geometry as OPS: the
approach from `q_init` to any pick configuration (the TCP at the pick point, the approach axis
horizontal, at yaws every `planner.yaw_step_deg` all round, the tool's y axis down, or up too with
`tool.either_way_up`; gripper, wrist and forearm capsules), then, with the truss held under the TCP,
the way from the pick configuration reached to any horizontal pose at the place point (yaws every
15 degrees). Where no way out starts from the pick configuration the approach reached, that one is
dropped and the approach planned again (`_ATTEMPTS` in all). Each query is RRT-Connect, AORRTC
(standing for the paper's RRT*-connect) or PRM* (standing for Lazy-PRM*, which the OMPL wheel does
not bind), simplified, then timed under the servo stream's speed, acceleration and jerk limits with
blends through the via points (`time_parameterization`), the cut dwell between approach and
retract: the same trajectory format, phases and limits as OPS's rollout, so cycle times compare
fairly. The planner chooses its goals itself, so its success is its own.

A configuration is free when it keeps `planner.baseline_clearance` from the modelled stems, except
where a leg's start (the pick pose, with the truss right beside its stem) keeps less: that leg then
plans with half the start's clearance as its margin, and checks motions finely enough that no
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
from harvestd.control.swept_check import SweptCheck, lever_arms
from harvestd.control.time_parameterization import Dwell, Move, TimedTrajectory, TrajectoryError, time_parameterize
from harvestd.control.transforms import approach_poses
from harvestd.vision.environment import EnvironmentModel, build_environment_model
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]

_FINEST_STEP = 5e-4  # m: the finest motion-check resolution a tight leg gets
_PLACE_YAW_STEP = math.radians(15.0)
_ATTEMPTS = 3  # approaches planned, each to the pick configurations left, before the pick is refused


@dataclass(frozen=True)
class PickTask:
    """What a pick asks of a baseline: from where, which point to cut at, where to drop the truss."""

    q_init: tuple[float, ...]
    pick_point: tuple[float, float, float]
    place_point: tuple[float, float, float]


def horizontal_configurations(
    kinematics: ArmKinematics, point: ArrayLike, yaw_step: float, either_way_up: bool
) -> FloatArray:
    """Every IK solution (n, 6) within the joint limits of the horizontal-approach poses at `point`, at
    yaws every `yaw_step` all round, tool y down (and up where either way up will do)."""
    yaws = np.arange(-math.pi, math.pi - 1e-9, yaw_step)
    ups = (False, True) if either_way_up else (False,)
    poses = np.concatenate([approach_poses(np.asarray(point, dtype=float), yaws, up) for up in ups])
    return np.concatenate([*kinematics.ik_batch(poses), np.zeros((0, 6))])


@dataclass(frozen=True)
class BaselineQuery:
    """Everything a worker process needs, as plain picklable data."""

    planner: BaselineName
    stems: tuple[StemCurve, ...]
    task: PickTask
    config: Config
    seed: int


@dataclass(frozen=True)
class BaselinePlan:
    planner: str
    ok: bool
    reason: str | None
    plan_time_s: float  # the queries, their simplification and the timing, in the worker
    nodes: int  # summed over the queries
    trajectory: TimedTrajectory | None
    legs: tuple[LegResult, ...] = field(default=())
    plan_cpu_s: float = math.nan  # the same work in CPU time of the worker process (less hit by a busy machine)
    q_pick: tuple[float, ...] | None = None  # the pick configuration it chose

    @property
    def cycle_time_s(self) -> float:
        return self.trajectory.duration_s + self.plan_time_s if self.trajectory is not None else float("nan")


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
    p = config.planner
    task = query.task
    results: list[LegResult] = []

    def failed(reason: str) -> BaselinePlan:
        nodes = sum(r.nodes for r in results)
        elapsed, cpu = time.perf_counter() - started, time.process_time() - started_cpu
        return BaselinePlan(query.planner, False, reason, elapsed, nodes, None, tuple(results), cpu)

    def check(start: FloatArray, holding_truss: bool) -> SweptCheck:
        """Free at `planner.baseline_clearance`, or half the start's clearance where that is less; checked
        finely enough that certified motions keep >= 0 (they keep more than margin - step / 2)."""

        def clearance_fn(q: FloatArray) -> FloatArray:
            return clearance(kinematics, q, obstacles, capsules, holding_truss, floor_z=p.floor_z)

        margin = max(0.0, min(p.baseline_clearance, 0.5 * float(clearance_fn(start[None])[0])))
        step = max(_FINEST_STEP, min(p.baseline_check_step, 2.0 * margin))
        return SweptCheck(clearance_fn, levers, margin, step)

    def leg(start: FloatArray, goals: FloatArray, motion_check: SweptCheck) -> LegResult:
        result = plan_leg(
            query.planner,
            start,
            goals,
            motion_check,
            kinematics.lower,
            kinematics.upper,
            p.baseline_timeout_s,
            p.baseline_optimize_s,
            p.baseline_simplify_s,
        )
        results.append(result)
        return result

    q_init = np.array(task.q_init)
    way_up = config.tool.either_way_up
    picks = horizontal_configurations(kinematics, task.pick_point, math.radians(p.yaw_step_deg), way_up)
    places = horizontal_configurations(kinematics, task.place_point, _PLACE_YAW_STEP, way_up)
    if not len(picks):
        return failed("no IK solution within the joint limits at the pick point for any yaw")
    if not len(places):
        return failed(f"the place point {list(task.place_point)} has no reachable horizontal pose")
    approach_check = check(q_init, False)
    approach = carry = None
    out_check = approach_check
    why = "no path"
    for _ in range(_ATTEMPTS):
        reached = leg(q_init, picks, approach_check)
        if reached.path is None:
            return failed(f"approach: {reached.reason}")
        q_pick = reached.path[-1]
        out_check = check(q_pick, True)
        out = leg(q_pick, places, out_check)
        if out.path is not None:
            approach, carry = reached.path, out.path
            break
        why = out.reason or why
        picks = picks[np.abs(picks - q_pick).max(axis=1) > 1e-9]
        if not len(picks):
            break
    if approach is None or carry is None:
        return failed(f"retract: {why} (from every pick configuration the approach reached)")
    if len(carry) == 2:  # one straight move out: its first half is the retract, the rest the place
        carry = np.array([carry[0], 0.5 * (carry[0] + carry[1]), carry[1]])
    program: list[Move | Dwell] = [
        Move(approach, ("approach",) * (len(approach) - 1)),
        Dwell("cut", config.tool.cut_dwell_s),
        Move(carry, ("retract",) + ("place",) * (len(carry) - 2)),
    ]
    # The blends are re-checked at what the planned motions are certified to keep (margin - step / 2:
    # an interval accepted on its free ends may dip by half its sweep), so the polyline itself passes.
    timing_checks = {
        phase: dataclasses.replace(c, margin=c.margin - 0.5 * c.step)
        for phase, c in (("approach", approach_check), ("retract", out_check), ("place", out_check))
    }
    try:
        trajectory = time_parameterize(
            program,
            JointLimits.for_plans(config),
            1.0 / config.servo.rate_hz,
            p.baseline_blend_radius,
            lambda q, phase: timing_checks[phase].polyline_is_free(q),
        )
    except TrajectoryError as exc:
        return failed(f"timing: {exc}")
    nodes = sum(r.nodes for r in results)
    elapsed, cpu = time.perf_counter() - started, time.process_time() - started_cpu
    chosen = tuple(float(v) for v in approach[-1])
    return BaselinePlan(query.planner, True, None, elapsed, nodes, trajectory, tuple(results), cpu, chosen)


def pick_deadline_s(config: Config) -> float:
    """Wall-clock limit of one pick in a worker: its queries' budgets, with room for overruns.

    OMPL checks its termination condition between iterations (and AORRTC simplifies each solution to
    the end), so a query may overrun its budget; a pick that overruns all of it five times over is
    taken to be stuck in native code and its process is killed.
    """
    p = config.planner
    return 5.0 * 2 * _ATTEMPTS * (p.baseline_timeout_s + p.baseline_optimize_s + p.baseline_simplify_s) + 10.0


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
                    process: BaseProcess = self._context.Process(target=_pick_worker, args=(query, sender), daemon=True)
                    process.start()
                    sender.close()
                    running[receiver] = (index, query, process, time.monotonic())
                now = time.monotonic()
                next_deadline = min(started for *_, started in running.values()) + self._deadline_s
                ready = wait(list(running), timeout=max(0.0, next_deadline - now))
                for receiver in [r for r in running if r in ready]:
                    index, query, process, _ = running.pop(receiver)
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
) -> tuple[EnvironmentModel, BaselinePlan]:
    """`harvestd plan --planner X`: the stem model from the cloud, then the pick by `planner` in a worker.

    The baseline's `plan_time_s` includes the environment model, as OPS's own plan time does.
    """
    started, started_cpu = time.perf_counter(), time.thread_time()
    environment = build_environment_model(cloud, pick_point, config.environment, config.camera.base_from_camera_xyz)
    modelled, modelled_cpu = time.perf_counter() - started, time.thread_time() - started_cpu
    place = config.planner.place_point if place_point is None else place_point
    task = PickTask(tuple(float(v) for v in np.asarray(q_init, dtype=float)), _vec3(pick_point), _vec3(place))
    plan = plan_pick_in_worker(BaselineQuery(planner, environment.stems, task, config, seed))
    return environment, with_environment_time(plan, modelled, modelled_cpu)


def with_environment_time(plan: BaselinePlan, seconds: float, cpu_seconds: float) -> BaselinePlan:
    """The baseline's plan time with the environment model's added."""
    return dataclasses.replace(plan, plan_time_s=plan.plan_time_s + seconds, plan_cpu_s=plan.plan_cpu_s + cpu_seconds)


def _vec3(v: ArrayLike) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float)
    return (float(a[0]), float(a[1]), float(a[2]))
