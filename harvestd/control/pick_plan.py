"""One pick planned end to end: the planner's result in the plan file's terms, whichever planner made it.

`plan_pick_ops` is OPS as `harvestd plan` and the daemon run it: the OPS plan (cloud -> environment
model -> sub-spaces -> pose -> waypoints, timed as the plan time), then the rollout of the
task-priority controller through its waypoints (the trajectory the servo loop streams). When the
rollout fails on the model (a waypoint not reached, or the arm halted at a modelled stem), the best
picks of the other feasible sub-spaces are rolled out in turn; building their waypoints counts as
planning time, rolling them out as rollout time.

`PickPlan` is general enough for the OMPL baselines to fill (stems, goal configuration, nodes,
trajectory): any trajectory with `dt`, `q` (N, 6) and `phase` (N,) will do.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.config import Config
from harvestd.control.collision import StemObstacles
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.ops import OpsPlanner
from harvestd.control.ops_types import OpsPlan
from harvestd.control.rejections import Rejection
from harvestd.control.rollout import RolloutResult, rollout
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]


class JointStream(Protocol):
    """Any planner's joint stream: a sample every `dt` (s), `q` (N, 6) in rad, a phase per sample."""

    @property
    def dt(self) -> float: ...

    @property
    def q(self) -> FloatArray: ...

    @property
    def phase(self) -> tuple[str, ...]: ...


@dataclass(frozen=True)
class SubspaceChoice:
    """The sub-space a pick goes through and the approach yaw in it (rad, from the base's -y axis)."""

    index: int
    theta_range: tuple[float, float]
    theta: float


@dataclass(frozen=True)
class PickPlan:
    """What the plan file says about one pick (`docs/formats.md`)."""

    ok: bool
    reason: str | None
    planner: str
    plan_time_s: float  # from the cloud: the environment model and the planner (for OPS, its fallbacks' paths too)
    stems: tuple[StemCurve, ...]
    subspace: SubspaceChoice | None
    q_pick: tuple[float, ...] | None
    nodes: int
    trajectory: JointStream | None
    rollout_time_s: float | None = None  # the controller's closed-loop rollout, standing for execution
    plan_cpu_s: float | None = None  # OPS: `plan_time_s` in CPU time of the planning thread

    @property
    def duration_s(self) -> float | None:
        """The trajectory's duration: sample 0 is the start, so (N - 1) dt."""
        return None if self.trajectory is None else (len(self.trajectory.q) - 1) * self.trajectory.dt

    @property
    def cycle_time_s(self) -> float | None:
        duration = self.duration_s
        return None if duration is None else duration + self.plan_time_s


def subspace_of(plan: OpsPlan, index: int, theta: float) -> SubspaceChoice:
    sub_space = plan.sub_space(index)
    return SubspaceChoice(index, sub_space.theta_range, theta)


def plan_pick_ops(
    cloud: ArrayLike,
    pick_point: ArrayLike,
    q_init: ArrayLike,
    place_point: ArrayLike | None,
    config: Config,
    planner: OpsPlanner | None = None,
) -> tuple[PickPlan, OpsPlan, RolloutResult | None]:
    """OPS plan and rollout (falling back on the other sub-spaces' best picks), as a plan-file plan.

    Returns the plan, the OPS plan behind it and the successful (or last failed) rollout.
    """
    planner = planner or OpsPlanner(config)
    kinematics: ArmKinematics = planner.kinematics
    ops = planner.plan(cloud, pick_point, q_init, place_point)
    stems = ops.stems
    if not ops.ok or ops.chosen is None:
        plan_cpu = ops.environment_cpu_s + ops.plan_cpu_s
        return (
            _refusal(ops, ops.reason or "no plan", ops.environment_time_s + ops.plan_time_s, None, plan_cpu),
            ops,
            None,
        )

    obstacles = StemObstacles(stems)
    q0 = np.asarray(q_init, dtype=float)
    pick = np.asarray(ops.pick_point)
    place = np.asarray(planner.params.place_point if place_point is None else place_point, dtype=float)
    plan_time, rollout_time = ops.environment_time_s + ops.plan_time_s, 0.0
    plan_cpu = ops.environment_cpu_s + ops.plan_cpu_s
    attempts = [(ops.chosen, ops.waypoints)]
    result: RolloutResult | None = None
    failures: list[str] = []
    for index in range(1 + len(ops.alternatives)):
        if index >= len(attempts):
            started, started_cpu = time.perf_counter(), time.thread_time()
            candidate = ops.alternatives[index - 1]
            path = planner.path(pick, candidate, q0, place, obstacles)
            plan_time += time.perf_counter() - started
            plan_cpu += time.thread_time() - started_cpu
            if isinstance(path, Rejection):
                failures.append(f"sub-space {candidate.sub_space}: {path}")
                attempts.append((candidate, ()))
                continue
            attempts.append((candidate, path[0]))
        candidate, waypoints = attempts[index]
        if not waypoints:
            continue
        result = rollout(waypoints, q0, obstacles, kinematics, config)
        rollout_time += result.compute_time_s
        if result.ok:
            plan = PickPlan(
                ok=True,
                reason=None,
                planner="ops",
                plan_time_s=plan_time,
                stems=stems,
                subspace=subspace_of(ops, candidate.sub_space, candidate.theta),
                q_pick=candidate.q,
                nodes=1 + len(waypoints),
                trajectory=result.trajectory,
                rollout_time_s=rollout_time,
                plan_cpu_s=plan_cpu,
            )
            return plan, ops, result
        failures.append(f"sub-space {candidate.sub_space}: {result.reason}")
    reason = "the controller did not complete the pick on the stem model (" + "; ".join(failures) + ")"
    return _refusal(ops, reason, plan_time, rollout_time, plan_cpu), ops, result


def _refusal(ops: OpsPlan, reason: str, plan_time: float, rollout_time: float | None, plan_cpu: float) -> PickPlan:
    return PickPlan(
        ok=False,
        reason=reason,
        planner="ops",
        plan_time_s=plan_time,
        stems=ops.stems,
        subspace=None,
        q_pick=None,
        nodes=0,
        trajectory=None,
        rollout_time_s=rollout_time,
        plan_cpu_s=plan_cpu,
    )
