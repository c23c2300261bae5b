"""Runs every planner on N simulated pick scenes and judges each trajectory against the ground truth.

Order of work, so that timings are not disturbed by each other: all scenes are generated and OPS
plans each one in this process first (as `harvestd plan` does: `plan_pick_ops`), which also yields
the stem model and the goal configurations the baselines plan to (the same as OPS's); then the
baselines run in `workers` forked processes, each pick in a fresh one, seeded with the scene's seed;
finally every trajectory is checked against the scene's true stems and pick point.

Times, the same way for every planner (wall clock, in the process that plans):

- environment time: the cloud to the stem model (`build_environment_model`), done once per scene
  and shared by all planners; its own column.
- plan time: the stem model to the plan. OPS: sub-spaces, pose and waypoints (and the paths of the
  fallback sub-spaces it needed). A baseline: the goal configurations it takes from OPS (OPS's plan
  time) plus its three OMPL queries, their simplification and the time parameterisation.
- rollout time (OPS only): computing the task-priority controller closed-loop through the
  waypoints. The controller is the execution: on the arm it runs tick by tick while the arm moves
  (about 1 ms of each 8 ms tick), so it is reported beside the plan time, not in it.
- cycle time: environment + plan + the trajectory's duration; beside it the floor of the trajectory's
  stops (`checks.cycle_floor`, at the planning limits), which no planner could beat.

The plan time is also taken in CPU time (the planning thread's; a baseline's worker process's), which
a busy shared machine inflates far less than the wall clock.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from harvestd.benchmarking.checks import GroundTruthJudge, cycle_floor
from harvestd.benchmarking.report import RunRecord
from harvestd.config import Config
from harvestd.control.baselines import (
    BaselinePlan,
    BaselinePool,
    BaselineQuery,
    goals_from_ops,
    pick_deadline_s,
    with_goal_time,
)
from harvestd.control.collision import RobotCapsules
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimits
from harvestd.control.ops import OpsPlan, OpsPlanner
from harvestd.control.pick_plan import plan_pick_ops
from sim_drivers.greenhouse import PickScene, pick_scene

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
    environment_time_s: float = math.nan  # the cloud to the stem model (the scene's, shared by all planners)
    rollout_time_s: float = math.nan  # OPS: the controller's closed-loop run
    plan_cpu_s: float = math.nan  # the plan time in CPU time of the planning thread (process, for a baseline)


def run_bench(
    config: Config,
    scenes: int,
    first_seed: int,
    planners: Sequence[str],
    workers: int,
    progress: Progress,
) -> list[RunRecord]:
    kinematics = ArmKinematics.from_config(config)
    judge = GroundTruthJudge(kinematics, RobotCapsules.from_tool_config(config.tool))
    ops = OpsPlanner(config, kinematics)
    cases: list[PickScene] = []
    picks: dict[tuple[str, int], PlannedPick] = {}
    queries: list[BaselineQuery] = []
    ops_plans: dict[int, OpsPlan] = {}
    baselines = [p for p in planners if p != "ops"]
    started = time.perf_counter()
    for i in range(scenes):
        scene = pick_scene(first_seed + i, config)
        cases.append(scene)
        ops_plan, ops_pick = _plan_ops(config, ops, scene)
        ops_plans[scene.seed] = ops_plan
        if "ops" in planners:
            picks["ops", scene.seed] = ops_pick
        goals = goals_from_ops(ops_plan, kinematics)
        for name in baselines:
            if goals is None:
                picks[name, scene.seed] = _refused(name, f"no goal: OPS refused ({ops_plan.reason})", ops_plan)
            else:
                queries.append(BaselineQuery(name, ops_plan.stems, goals, config, scene.seed))  # type: ignore[arg-type]
        progress(f"scene {i + 1}/{scenes} (seed {scene.seed}): OPS {_outcome(ops_pick)}")
    environment = {seed: plan.environment_time_s for seed, plan in ops_plans.items()}
    if queries:
        progress(f"{len(queries)} baseline picks on {workers} worker processes")
        pool = BaselinePool(workers, pick_deadline_s(config))
        for done, (index, plan) in enumerate(pool.run(queries), 1):
            query = queries[index]
            pick = _from_baseline(
                with_goal_time(plan, ops_plans[query.seed], environment=False), environment[query.seed]
            )
            picks[query.planner, query.seed] = pick
            progress(f"{done}/{len(queries)} seed {query.seed} {query.planner}: {_outcome(pick)}")
    records = []
    limits = JointLimits.for_plans(config)
    for scene in cases:
        for name in planners:
            pick = picks[name, scene.seed]
            records.append(_judge(judge, limits, config.tool.cut_dwell_s, scene, pick))
    progress(f"done in {time.perf_counter() - started:.0f} s")
    return records


def _judge(
    judge: GroundTruthJudge, floor_limits: JointLimits, cut_dwell_s: float, scene: PickScene, pick: PlannedPick
) -> RunRecord:
    """The pick against the scene's truth, with its cycle floor at the limits every planner is timed to."""
    if not pick.ok or pick.q is None or pick.phase is None:
        return RunRecord(
            planner=pick.planner,
            scene_seed=scene.seed,
            planned=False,
            success=False,
            reason=pick.reason or "no plan",
            plan_time_s=pick.plan_time_s,
            environment_time_s=pick.environment_time_s,
            rollout_time_s=pick.rollout_time_s,
            plan_cpu_s=pick.plan_cpu_s,
            cycle_time_s=math.nan,
            nodes=pick.nodes,
            min_clearance_m=math.nan,
            pick_error_m=math.nan,
            approach_tilt_deg=math.nan,
            collided=False,
        )
    check = judge.check(pick.q, pick.phase, scene.greenhouse.stems, scene.pick_point)
    return RunRecord(
        planner=pick.planner,
        scene_seed=scene.seed,
        planned=True,
        success=check.success,
        reason=check.reason,
        plan_time_s=pick.plan_time_s,
        environment_time_s=pick.environment_time_s,
        rollout_time_s=pick.rollout_time_s,
        plan_cpu_s=pick.plan_cpu_s,
        cycle_time_s=pick.cycle_time_s,
        nodes=pick.nodes,
        min_clearance_m=check.min_clearance_m,
        pick_error_m=check.pick_error_m,
        approach_tilt_deg=check.approach_tilt_deg,
        collided=check.collided,
        cycle_floor_s=cycle_floor(pick.q, pick.phase, floor_limits, cut_dwell_s),
    )


def _from_baseline(plan: BaselinePlan, environment_time_s: float) -> PlannedPick:
    trajectory = plan.trajectory
    return PlannedPick(
        planner=plan.planner,
        ok=plan.ok,
        reason=plan.reason,
        plan_time_s=plan.plan_time_s,
        nodes=plan.nodes,
        q=None if trajectory is None else trajectory.q,
        phase=None if trajectory is None else trajectory.phase,
        cycle_time_s=environment_time_s + plan.cycle_time_s,
        environment_time_s=environment_time_s,
        plan_cpu_s=plan.plan_cpu_s,
    )


def _refused(planner: str, reason: str, ops_plan: OpsPlan) -> PlannedPick:
    return PlannedPick(planner, False, reason, 0.0, 0, None, None, math.nan, ops_plan.environment_time_s)


def _outcome(pick: PlannedPick) -> str:
    if not pick.ok:
        return f"refused ({pick.reason})"
    return f"planned in {pick.plan_time_s * 1000:.0f} ms, cycle {pick.cycle_time_s:.2f} s"


def _plan_ops(config: Config, ops: OpsPlanner, scene: PickScene) -> tuple[OpsPlan, PlannedPick]:
    """OPS as `harvestd plan` runs it (`plan_pick_ops`): the pose, then the controller's rollout through the
    waypoints, falling back on the other sub-spaces' best picks when it does not complete."""
    pick, plan, _ = plan_pick_ops(scene.cloud, scene.pick_point, scene.q_init, scene.place_point, config, ops)
    environment = plan.environment_time_s
    plan_time = pick.plan_time_s - environment
    cpu = math.nan if pick.plan_cpu_s is None else pick.plan_cpu_s - plan.environment_cpu_s
    rollout_time = math.nan if pick.rollout_time_s is None else pick.rollout_time_s
    if not pick.ok or pick.trajectory is None:
        reason = pick.reason or "no plan"
        return plan, PlannedPick(
            "ops", False, reason, plan_time, 0, None, None, math.nan, environment, rollout_time, cpu
        )
    trajectory = pick.trajectory
    cycle = environment + plan_time + (len(trajectory.q) - 1) * trajectory.dt
    return plan, PlannedPick(
        "ops", True, None, plan_time, pick.nodes, trajectory.q, trajectory.phase, cycle, environment, rollout_time, cpu
    )
