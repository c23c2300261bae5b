"""Runs every planner on N bench scenes and judges each trajectory against the scene's truth.

Order of work, so that timings are not disturbed by each other: all scenes are generated
(`sim_drivers.scene_families.bench_scene`, a family per seed) and their truth settled first (from the
cache, else in `workers` processes: `truth.verdict.settle_all`); then OPS plans each scene in this
process, as `harvestd plan` does (`plan_pick_ops`); then the baselines run in `workers` forked
processes, each pick in a fresh one seeded with the scene's seed, over the same stem model, to goals
of their own; finally every trajectory is judged on the scene's true stems (`truth.judge`).

Times, the same way for every planner (wall clock, in the process that plans):

- environment time: the cloud to the stem model (`build_environment_model`), done once per scene
  and shared by all planners; its own column.
- plan time: the stem model to the plan. OPS: sub-spaces, pose and waypoints (and the paths of the
  fallback sub-spaces it needed). A baseline: its goal configurations, its OMPL queries, their
  simplification and the time parameterisation.
- rollout time (OPS only): computing the task-priority controller closed-loop through the
  waypoints. The controller is the execution: on the arm it runs tick by tick while the arm moves
  (about 1 ms of each 8 ms tick), so it is reported beside the plan time, not in it.
- cycle time: environment + plan + the trajectory's duration; beside it the floor of the trajectory's
  stops (`checks.cycle_floor`, at the planning limits), which no planner could beat.

The plan time is also taken in CPU time (the planning thread's; a baseline's worker process's), which
a busy shared machine inflates far less than the wall clock.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from harvestd.benchmarking.checks import cycle_floor
from harvestd.benchmarking.machine import CpuWatch
from harvestd.benchmarking.report import RunRecord
from harvestd.benchmarking.truth.judge import TruthJudge
from harvestd.benchmarking.truth.verdict import TruthCache, TruthProblem, TruthVerdict, settle_all
from harvestd.config import Config
from harvestd.control.acceptance import accepted, accepted_stream
from harvestd.control.baselines import BaselinePlan, BaselinePool, BaselineQuery, PickTask, pick_deadline_s
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimits
from harvestd.control.ompl_legs import is_baseline
from harvestd.control.ops import OpsPlanner
from harvestd.control.ops_types import OpsPlan
from harvestd.control.pick_plan import JointStream, plan_pick_ops
from sim_drivers.scene_families import BenchScene, bench_scene

FloatArray = NDArray[np.float64]
Progress = Callable[[str], None]


@dataclass(frozen=True)
class PlannedPick:
    """What any planner produced for one scene, in the plan file's terms."""

    planner: str
    ok: bool
    reason: str | None
    plan_time_s: float  # from the stem model
    nodes: int
    q: FloatArray | None  # (T, 6) every dt
    phase: tuple[str, ...] | None
    cycle_time_s: float  # environment + plan + the trajectory's duration
    trajectory_s: float = math.nan  # the trajectory's duration
    environment_time_s: float = math.nan  # the cloud to the stem model (the scene's, shared by all planners)
    rollout_time_s: float = math.nan  # OPS: the controller's closed-loop run
    plan_cpu_s: float = math.nan  # the plan time in CPU time of the planning thread (process, for a baseline)
    search: str = ""  # OPS: which of its searches found the plan (`PlanSearch`)


def truth_problem(scene: BenchScene, config: Config) -> TruthProblem:
    return TruthProblem(
        stems=scene.stems,
        ground_z=scene.ground_z,
        pick_point=(float(scene.pick_point[0]), float(scene.pick_point[1]), float(scene.pick_point[2])),
        q_init=tuple(float(v) for v in scene.q_init),
        config=config,
        seed=scene.seed,
    )


def run_bench(
    config: Config,
    scenes: int,
    first_seed: int,
    planners: Sequence[str],
    workers: int,
    progress: Progress,
    truth_cache: Path | None = None,
) -> list[RunRecord]:
    started, cpu = time.perf_counter(), CpuWatch.started()
    cases = [bench_scene(first_seed + i, config) for i in range(scenes)]
    problems = [truth_problem(scene, config) for scene in cases]
    verdicts: dict[int, TruthVerdict] = {}
    cache = TruthCache(truth_cache) if truth_cache is not None else None
    for done, (index, verdict) in enumerate(settle_all(problems, cache, workers), 1):
        verdicts[index] = verdict
        scene = cases[index]
        progress(f"truth {done}/{scenes} seed {scene.seed} ({scene.family.value}): {verdict.feasibility.value}")

    kinematics = ArmKinematics.from_config(config)
    ops = OpsPlanner(config, kinematics)
    streams = JointLimits.from_arm_config(config.arm)  # every plan as the daemon would accept it
    picks: dict[tuple[str, int], PlannedPick] = {}
    queries: list[BaselineQuery] = []
    environment: dict[int, float] = {}
    baselines = [p for p in planners if is_baseline(p)]
    for i, scene in enumerate(cases):
        ops_plan, ops_pick = _plan_ops(config, ops, scene, streams)
        environment[scene.seed] = ops_plan.environment_time_s
        if "ops" in planners:
            picks["ops", scene.seed] = ops_pick
        task = PickTask(
            tuple(float(v) for v in scene.q_init),
            (float(scene.pick_point[0]), float(scene.pick_point[1]), float(scene.pick_point[2])),
            (float(scene.place_point[0]), float(scene.place_point[1]), float(scene.place_point[2])),
        )
        for baseline in baselines:
            queries.append(BaselineQuery(baseline, ops_plan.stems, task, config, scene.seed))
        progress(f"scene {i + 1}/{scenes} (seed {scene.seed}, {scene.family.value}): OPS {_outcome(ops_pick)}")
    if queries:
        progress(f"{len(queries)} baseline picks on {workers} worker processes")
        pool = BaselinePool(workers, pick_deadline_s(config))
        for done, (index, plan) in enumerate(pool.run(queries), 1):
            query = queries[index]
            pick = _from_baseline(plan, environment[query.seed], streams)
            picks[query.planner, query.seed] = pick
            progress(f"{done}/{len(queries)} seed {query.seed} {query.planner}: {_outcome(pick)}")
    records = []
    judge = TruthJudge(config)
    limits = JointLimits.for_plans(config)
    for index, scene in enumerate(cases):
        for name in planners:
            records.append(
                _judge(judge, limits, config.tool.cut_dwell_s, scene, verdicts[index], picks[name, scene.seed])
            )
    progress(f"done in {time.perf_counter() - started:.0f} s, VM steal {100 * cpu.steal():.1f} % of the CPU time")
    return records


def _judge(
    judge: TruthJudge,
    floor_limits: JointLimits,
    cut_dwell_s: float,
    scene: BenchScene,
    verdict: TruthVerdict,
    pick: PlannedPick,
) -> RunRecord:
    """The pick against the scene's truth, with its cycle floor at the limits every planner is timed to."""
    unplanned = RunRecord(
        planner=pick.planner,
        scene_seed=scene.seed,
        family=scene.family.value,
        truth=verdict.feasibility.value,
        truth_reason=verdict.reason,
        plan_time_s=pick.plan_time_s,
        environment_time_s=pick.environment_time_s,
        rollout_time_s=pick.rollout_time_s,
        plan_cpu_s=pick.plan_cpu_s,
        search=pick.search,
        planned=False,
        success=False,
        reason=pick.reason or "no plan",
        cycle_time_s=math.nan,
        trajectory_s=math.nan,
        nodes=pick.nodes,
        min_clearance_m=math.nan,
        pick_error_m=math.nan,
        approach_tilt_deg=math.nan,
        collided=False,
    )
    if not pick.ok or pick.q is None or pick.phase is None:
        return unplanned
    check = judge.check(pick.q, pick.phase, scene.stems, scene.ground_z, scene.pick_point, scene.place_point)
    return dataclasses.replace(
        unplanned,
        planned=True,
        success=check.success,
        reason=check.reason,
        cycle_time_s=pick.cycle_time_s,
        trajectory_s=pick.trajectory_s,
        min_clearance_m=check.min_clearance_m,
        pick_error_m=check.pick_error_m,
        approach_tilt_deg=check.approach_tilt_deg,
        collided=check.collided,
        cycle_floor_s=cycle_floor(pick.q, pick.phase, floor_limits, cut_dwell_s),
    )


def _from_baseline(plan: BaselinePlan, environment_time_s: float, limits: JointLimits) -> PlannedPick:
    stream = None if plan.trajectory is None or not plan.ok else accepted_stream(plan.trajectory, limits)
    trajectory = None if isinstance(stream, str) else stream
    return PlannedPick(
        planner=plan.planner,
        ok=plan.ok and trajectory is not None,
        reason=stream if isinstance(stream, str) else plan.reason,
        plan_time_s=plan.plan_time_s,
        nodes=plan.nodes,
        q=None if trajectory is None else trajectory.q,
        phase=None if trajectory is None else trajectory.phase,
        cycle_time_s=environment_time_s + plan.plan_time_s + _duration(trajectory),
        trajectory_s=_duration(trajectory),
        environment_time_s=environment_time_s,
        plan_cpu_s=plan.plan_cpu_s,
    )


def _duration(stream: JointStream | None) -> float:
    return math.nan if stream is None else (len(stream.q) - 1) * stream.dt


def _outcome(pick: PlannedPick) -> str:
    if not pick.ok:
        return f"refused ({pick.reason})"
    return f"planned in {pick.plan_time_s * 1000:.0f} ms, cycle {pick.cycle_time_s:.2f} s"


def _plan_ops(config: Config, ops: OpsPlanner, scene: BenchScene, limits: JointLimits) -> tuple[OpsPlan, PlannedPick]:
    """OPS as `harvestd plan` runs it (`plan_pick_ops`, `acceptance.accepted`): the pose, then the controller's
    rollout through the waypoints, falling back on the other sub-spaces' best picks when it does not complete."""
    pick, plan, _ = plan_pick_ops(scene.cloud, scene.pick_point, scene.q_init, scene.place_point, config, ops)
    pick = accepted(pick, limits)
    environment = plan.environment_time_s
    plan_time = pick.plan_time_s - environment
    cpu = math.nan if pick.plan_cpu_s is None else pick.plan_cpu_s - plan.environment_cpu_s
    rollout_time = math.nan if pick.rollout_time_s is None else pick.rollout_time_s
    if not pick.ok or pick.trajectory is None:
        reason = pick.reason or "no plan"
        return plan, PlannedPick(
            "ops", False, reason, plan_time, 0, None, None, math.nan, math.nan, environment, rollout_time, cpu
        )
    trajectory = pick.trajectory
    duration = _duration(trajectory)
    cycle = environment + plan_time + duration
    return plan, PlannedPick(
        "ops",
        True,
        None,
        plan_time,
        pick.nodes,
        trajectory.q,
        trajectory.phase,
        cycle,
        duration,
        environment,
        rollout_time,
        cpu,
        plan.search.value,
    )
