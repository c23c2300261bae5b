"""The bench's Table 1: per-planner figures over the scenes, as text, CSV and a PNG of distributions.

Figures follow the paper's Table 1 (plan time, cycle time, nodes, success rate) plus the smallest
clearance to the ground-truth stems. Plan and cycle times and nodes are taken over the scenes a
planner produced a plan for; the success rate is over all scenes (a refusal or timeout is a failed
pick). The paper's numbers (real greenhouse, AUBO arm, i7 CPU) stand beside for reference:
AORRTC stands for its RRT*-connect and PRM* for its Lazy-PRM*; it has no plain RRT-Connect.

Columns: `env ms` the environment model (cloud -> stems, the same for every planner of a scene);
`plan ms` the stem model -> the plan (wall clock; `cpu` the same in CPU time); `ctrl s` OPS's
controller run closed-loop (the execution, computed tick by tick as the arm moves); `cycle s`
environment + plan + the trajectory's duration (see `runner`); `floor s` what no plan through the
same stops could beat (`checks.cycle_floor`): how far from the optimum each planner's cycle is.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class PaperFigures:
    name: str
    plan_time_s: float
    cycle_time_s: float
    nodes: int
    success_rate: float


PAPER_TABLE1: dict[str, PaperFigures] = {
    "ops": PaperFigures("OPS", 0.85, 12.51, 5, 0.9981),
    "aorrtc": PaperFigures("RRT*-connect", 1.15, 18.19, 1578, 0.9952),
    "prmstar": PaperFigures("Lazy-PRM*", 2.39, 26.75, 2412, 0.9875),
}


@dataclass(frozen=True)
class RunRecord:
    """One planner on one scene, after the ground-truth check (one row of runs.csv)."""

    planner: str
    scene_seed: int
    planned: bool  # the planner returned a trajectory
    success: bool  # ... that reaches the pick pose and touches no ground-truth stem
    reason: str  # why not, empty on success
    plan_time_s: float  # from the stem model to the plan
    cycle_time_s: float  # environment + plan + trajectory; NaN without a trajectory
    nodes: int
    min_clearance_m: float  # over every sample, to the ground-truth stems; NaN without a trajectory
    pick_error_m: float  # TCP to the true pick point at the cut; NaN without a trajectory
    approach_tilt_deg: float  # approach axis from horizontal at the cut; NaN without a trajectory
    collided: bool
    environment_time_s: float = math.nan  # the cloud to the stem model, shared by all planners of a scene
    rollout_time_s: float = math.nan  # OPS: the controller's closed-loop run (the execution, not planning)
    plan_cpu_s: float = math.nan  # the plan time in CPU time (the planning thread's; a baseline's worker process)
    cycle_floor_s: float = math.nan  # `checks.cycle_floor` of the trajectory: no plan through its stops is shorter


@dataclass(frozen=True)
class PlannerSummary:
    """One row of the table (table.csv)."""

    planner: str
    scenes: int
    planned: int
    successes: int
    success_rate: float
    collisions: int
    plan_time_median_s: float
    plan_time_p95_s: float
    plan_cpu_median_s: float
    environment_time_median_s: float
    rollout_time_median_s: float
    cycle_time_mean_s: float
    cycle_time_median_s: float
    cycle_floor_mean_s: float  # over the same picks: the floor of their stops (see `checks.cycle_floor`)
    cycle_floor_median_s: float
    nodes_mean: float
    min_clearance_m: float  # smallest over all trajectories
    min_clearance_median_m: float  # median of each trajectory's smallest
    paper_plan_time_s: float
    paper_cycle_time_s: float
    paper_nodes: float
    paper_success_rate: float


def summarize(records: Sequence[RunRecord], planners: Sequence[str]) -> list[PlannerSummary]:
    rows = []
    for planner in planners:
        mine = [r for r in records if r.planner == planner]
        planned = [r for r in mine if r.planned]
        plan_times = np.array([r.plan_time_s for r in planned])
        cycle_times = np.array([r.cycle_time_s for r in planned])
        clearances = np.array([r.min_clearance_m for r in planned])
        paper = PAPER_TABLE1.get(planner)
        rows.append(
            PlannerSummary(
                planner=planner,
                scenes=len(mine),
                planned=len(planned),
                successes=sum(r.success for r in mine),
                success_rate=sum(r.success for r in mine) / len(mine) if mine else math.nan,
                collisions=sum(r.collided for r in mine),
                plan_time_median_s=_stat(np.median, plan_times),
                plan_time_p95_s=_stat(lambda a: np.percentile(a, 95), plan_times),
                plan_cpu_median_s=_stat(np.median, _finite([r.plan_cpu_s for r in planned])),
                environment_time_median_s=_stat(np.median, _finite([r.environment_time_s for r in mine])),
                rollout_time_median_s=_stat(np.median, _finite([r.rollout_time_s for r in planned])),
                cycle_time_mean_s=_stat(np.mean, cycle_times),
                cycle_time_median_s=_stat(np.median, cycle_times),
                cycle_floor_mean_s=_stat(np.mean, _finite([r.cycle_floor_s for r in planned])),
                cycle_floor_median_s=_stat(np.median, _finite([r.cycle_floor_s for r in planned])),
                nodes_mean=_stat(np.mean, np.array([r.nodes for r in planned], dtype=float)),
                min_clearance_m=_stat(np.min, clearances),
                min_clearance_median_m=_stat(np.median, clearances),
                paper_plan_time_s=paper.plan_time_s if paper else math.nan,
                paper_cycle_time_s=paper.cycle_time_s if paper else math.nan,
                paper_nodes=paper.nodes if paper else math.nan,
                paper_success_rate=paper.success_rate if paper else math.nan,
            )
        )
    return rows


def format_table(rows: Sequence[PlannerSummary]) -> str:
    """Table 1 side by side, with the paper's figures in brackets."""
    header = (
        f"{'planner':<11} {'success':>16} {'coll':>4} {'env ms':>6} {'plan ms p50':>11} {'p95':>7} {'cpu p50':>7} "
        f"{'[paper s]':>9} "
        f"{'ctrl s':>6} "
        f"{'cycle s mean':>12} {'p50':>6} {'[paper]':>7} {'floor s mean':>12} {'p50':>5} "
        f"{'nodes':>7} {'[paper]':>7} {'clear mm min':>12} {'p50':>5}"
    )
    lines = [header, "-" * len(header)]
    for r in rows:
        name = PAPER_TABLE1[r.planner].name if r.planner in PAPER_TABLE1 else "-"
        success = f"{r.successes}/{r.scenes} {100 * r.success_rate:5.1f}%"
        lines.append(
            f"{r.planner:<11} {success:>16} {r.collisions:>4} {_f(1000 * r.environment_time_median_s, 6, 1)} "
            f"{_f(1000 * r.plan_time_median_s, 11, 1)} "
            f"{_f(1000 * r.plan_time_p95_s, 7, 1)} {_f(1000 * r.plan_cpu_median_s, 7, 1)} "
            f"{_f(r.paper_plan_time_s, 9, 2)} {_f(r.rollout_time_median_s, 6, 2)} "
            f"{_f(r.cycle_time_mean_s, 12, 2)} {_f(r.cycle_time_median_s, 6, 2)} {_f(r.paper_cycle_time_s, 7, 2)} "
            f"{_f(r.cycle_floor_mean_s, 12, 2)} {_f(r.cycle_floor_median_s, 5, 2)} "
            f"{_f(r.nodes_mean, 7, 0)} {_f(r.paper_nodes, 7, 0)} "
            f"{_f(1000 * r.min_clearance_m, 12, 1)} {_f(1000 * r.min_clearance_median_m, 5, 1)}"
            + (f"   paper: {name} {100 * r.paper_success_rate:.2f}%" if r.planner in PAPER_TABLE1 else "")
        )
    lines.extend(_versus(rows))
    return "\n".join(lines)


def _versus(rows: Sequence[PlannerSummary]) -> list[str]:
    """OPS against each baseline: how many times faster it plans and how much shorter its cycle is, and how
    much shorter any plan could be (the floor of the baseline's own picks, planning taking no time)."""
    ops = next((r for r in rows if r.planner == "ops"), None)
    if ops is None:
        return []
    lines = []
    for r in rows:
        if r is ops:
            continue
        faster = r.plan_time_median_s / ops.plan_time_median_s if ops.plan_time_median_s > 0 else math.nan
        faster_cpu = r.plan_cpu_median_s / ops.plan_cpu_median_s if ops.plan_cpu_median_s > 0 else math.nan
        shorter_mean = 100.0 * (1.0 - ops.cycle_time_mean_s / r.cycle_time_mean_s)
        shorter_median = 100.0 * (1.0 - ops.cycle_time_median_s / r.cycle_time_median_s)
        floor_mean = 100.0 * (1.0 - r.cycle_floor_mean_s / r.cycle_time_mean_s)
        floor_median = 100.0 * (1.0 - r.cycle_floor_median_s / r.cycle_time_median_s)
        lines.append(
            f"ops vs {r.planner}: plan time {faster:.1f}x faster (medians; CPU {faster_cpu:.1f}x); "
            f"cycle time {shorter_mean:.1f} % shorter (means), {shorter_median:.1f} % (medians); "
            f"any plan through its stops: at most {floor_mean:.1f} % and {floor_median:.1f} %"
        )
    return lines


def write_csv(path: Path, rows: Sequence[PlannerSummary] | Sequence[RunRecord]) -> None:
    if not rows:
        raise ValueError(f"{path}: nothing to write")
    with path.open("w", newline="", encoding="utf-8") as stream:
        writer = csv.DictWriter(stream, fieldnames=[f.name for f in fields(rows[0])])
        writer.writeheader()
        for row in rows:
            writer.writerow(asdict(row))


def write_plot(path: Path, records: Sequence[RunRecord], planners: Sequence[str]) -> None:
    """Box plots of plan time (log scale) and cycle time per planner."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    planned = {p: [r for r in records if r.planner == p and r.planned] for p in planners}
    labels = [p for p in planners if planned[p]]
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4.5))
    if labels:
        left.boxplot([[1000 * r.plan_time_s for r in planned[p]] for p in labels], tick_labels=labels)
        right.boxplot([[r.cycle_time_s for r in planned[p]] for p in labels], tick_labels=labels)
    left.set_yscale("log")
    left.set_ylabel("plan time (ms)")
    left.set_title("Plan time")
    right.set_ylabel("cycle time (s): trajectory + planning")
    right.set_title("Cycle time")
    for axis in (left, right):
        axis.grid(True, axis="y", alpha=0.3)
    scenes = len({r.scene_seed for r in records})
    figure.suptitle(f"harvestd bench: {scenes} simulated scenes")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _finite(values: Sequence[float]) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    return array[np.isfinite(array)]


def _stat(function: object, values: np.ndarray) -> float:
    return float(function(values)) if values.size else math.nan  # type: ignore[operator]


def _f(value: float, width: int, digits: int) -> str:
    return f"{'-':>{width}}" if math.isnan(value) else f"{value:>{width}.{digits}f}"
