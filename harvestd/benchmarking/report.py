"""The bench's table: per planner, per scene family and over all, as text, CSV and a PNG of distributions.

What counts (the truth's verdict on each scene, `truth.verdict`):

- `feasible planned`: of the scenes where the truth found a pick, those the planner planned and the
  judge passed (the cut at the pick point, nothing touching a true stem, the truss over the bin);
- `infeasible refused`: of the scenes the truth proved infeasible, those the planner refused;
- `unsettled`: scenes neither proven nor shown feasible, reported apart (how many the planner
  planned successfully), counted neither way;
- `coll`: trajectories that touch a true stem or the ground, whatever the scene;
- `fb`: successful picks found by OPS's sampling fallback;
- plan time p50 / p95 over every scene the planner was asked (refusals take time too), the
  stem model to the plan (`env ms`, the cloud to the stem model, is the same for every planner);
- trajectory and cycle time (environment + plan + trajectory) over the planner's successful picks,
  beside the cycle floor of the same picks (`checks.cycle_floor`: no plan through their stops is shorter).

The paper's Table 1 (real greenhouse, AUBO arm, i7 CPU) stands beside: OPS 0.85 s plan, 12.51 s cycle,
5 nodes, 99.81 %; its RRT*-connect (AORRTC here) and Lazy-PRM* (PRM* here).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import SupportsFloat

import numpy as np

from harvestd.benchmarking.truth.verdict import Feasibility

OVERALL = "all"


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
    """One planner on one scene, after the judge (one row of runs.csv)."""

    planner: str
    scene_seed: int
    family: str
    truth: str  # Feasibility value
    truth_reason: str
    planned: bool  # the planner returned a trajectory
    success: bool  # ... that the judge passed
    reason: str  # why not, empty on success
    plan_time_s: float  # from the stem model to the plan
    cycle_time_s: float  # environment + plan + trajectory; NaN without a trajectory
    trajectory_s: float  # NaN without a trajectory
    nodes: int
    min_clearance_m: float  # over every sample, to the true stems and ground; NaN without a trajectory
    pick_error_m: float  # TCP to the true pick point at the cut; NaN without a trajectory
    approach_tilt_deg: float  # approach axis or blades from horizontal at the cut; NaN without a trajectory
    collided: bool
    environment_time_s: float = math.nan  # the cloud to the stem model, shared by all planners of a scene
    rollout_time_s: float = math.nan  # OPS: the controller's closed-loop run (the execution, not planning)
    plan_cpu_s: float = math.nan  # the plan time in CPU time (the planning thread's; a baseline's worker process)
    cycle_floor_s: float = math.nan  # `checks.cycle_floor` of the trajectory: no plan through its stops is shorter
    search: str = ""  # OPS: which of its searches found the plan, `structured` or `sampled`


@dataclass(frozen=True)
class Summary:
    """One row of the table (table.csv): a planner over one family, or over all."""

    planner: str
    family: str
    scenes: int
    feasible: int
    feasible_planned: int
    infeasible: int
    infeasible_refused: int
    unsettled: int
    unsettled_planned: int
    collisions: int
    sampled: int  # successful picks OPS's sampling fallback found
    plan_time_median_s: float
    plan_time_p95_s: float
    plan_cpu_median_s: float
    environment_time_median_s: float
    rollout_time_median_s: float
    trajectory_mean_s: float
    trajectory_median_s: float
    cycle_time_mean_s: float
    cycle_time_median_s: float
    cycle_floor_mean_s: float
    cycle_floor_median_s: float
    nodes_mean: float
    min_clearance_m: float

    @property
    def feasible_rate(self) -> float:
        return self.feasible_planned / self.feasible if self.feasible else math.nan

    @property
    def refused_rate(self) -> float:
        return self.infeasible_refused / self.infeasible if self.infeasible else math.nan


def summarize(records: Sequence[RunRecord], planners: Sequence[str]) -> list[Summary]:
    """Per planner: one row per family (in order of first appearance), then the overall row."""
    families = list(dict.fromkeys(r.family for r in records))
    rows = []
    for planner in planners:
        mine = [r for r in records if r.planner == planner]
        for family in [*families, OVERALL]:
            group = mine if family == OVERALL else [r for r in mine if r.family == family]
            if group:
                rows.append(_summary(planner, family, group))
    return rows


def _summary(planner: str, family: str, group: Sequence[RunRecord]) -> Summary:
    feasible = [r for r in group if r.truth == Feasibility.FEASIBLE]
    infeasible = [r for r in group if r.truth == Feasibility.INFEASIBLE]
    unsettled = [r for r in group if r.truth == Feasibility.UNSETTLED]
    good = [r for r in group if r.success]
    plan_times = _finite([r.plan_time_s for r in group])
    return Summary(
        planner=planner,
        family=family,
        scenes=len(group),
        feasible=len(feasible),
        feasible_planned=sum(r.success for r in feasible),
        infeasible=len(infeasible),
        infeasible_refused=sum(not r.planned for r in infeasible),
        unsettled=len(unsettled),
        unsettled_planned=sum(r.success for r in unsettled),
        collisions=sum(r.collided for r in group),
        sampled=sum(r.success and r.search == "sampled" for r in group),
        plan_time_median_s=_stat(np.median, plan_times),
        plan_time_p95_s=_stat(lambda a: np.percentile(a, 95), plan_times),
        plan_cpu_median_s=_stat(np.median, _finite([r.plan_cpu_s for r in group])),
        environment_time_median_s=_stat(np.median, _finite([r.environment_time_s for r in group])),
        rollout_time_median_s=_stat(np.median, _finite([r.rollout_time_s for r in good])),
        trajectory_mean_s=_stat(np.mean, _finite([r.trajectory_s for r in good])),
        trajectory_median_s=_stat(np.median, _finite([r.trajectory_s for r in good])),
        cycle_time_mean_s=_stat(np.mean, _finite([r.cycle_time_s for r in good])),
        cycle_time_median_s=_stat(np.median, _finite([r.cycle_time_s for r in good])),
        cycle_floor_mean_s=_stat(np.mean, _finite([r.cycle_floor_s for r in good])),
        cycle_floor_median_s=_stat(np.median, _finite([r.cycle_floor_s for r in good])),
        nodes_mean=_stat(np.mean, np.array([r.nodes for r in good], dtype=float)),
        min_clearance_m=_stat(np.min, _finite([r.min_clearance_m for r in group if r.planned])),
    )


def format_table(rows: Sequence[Summary]) -> str:
    """The table, a block per planner, then OPS against each baseline (overall rows)."""
    header = (
        f"{'planner':<11} {'family':<18} {'feasible planned':>17} {'infeas. refused':>15} {'unsettled':>9} "
        f"{'coll':>4} {'fb':>3} {'env ms':>6} {'plan ms p50':>11} {'p95':>7} {'cpu p50':>7} {'ctrl s':>6} "
        f"{'traj s mean':>11} {'p50':>5} {'cycle s mean':>12} {'p50':>5} {'floor s mean':>12} {'p50':>5} "
        f"{'nodes':>5} {'clear mm':>8}"
    )
    lines = [header, "-" * len(header)]
    for r in rows:
        feasible = f"{r.feasible_planned}/{r.feasible} {_percent(r.feasible_rate)}"
        refused = f"{r.infeasible_refused}/{r.infeasible} {_percent(r.refused_rate)}"
        unsettled = f"{r.unsettled_planned}/{r.unsettled}" if r.unsettled else "-"
        lines.append(
            f"{r.planner:<11} {r.family:<18} {feasible:>17} {refused:>15} {unsettled:>9} {r.collisions:>4} "
            f"{r.sampled:>3} "
            f"{_f(1000 * r.environment_time_median_s, 6, 1)} {_f(1000 * r.plan_time_median_s, 11, 1)} "
            f"{_f(1000 * r.plan_time_p95_s, 7, 1)} {_f(1000 * r.plan_cpu_median_s, 7, 1)} "
            f"{_f(r.rollout_time_median_s, 6, 2)} {_f(r.trajectory_mean_s, 11, 2)} {_f(r.trajectory_median_s, 5, 2)} "
            f"{_f(r.cycle_time_mean_s, 12, 2)} {_f(r.cycle_time_median_s, 5, 2)} "
            f"{_f(r.cycle_floor_mean_s, 12, 2)} {_f(r.cycle_floor_median_s, 5, 2)} "
            f"{_f(r.nodes_mean, 5, 0)} {_f(1000 * r.min_clearance_m, 8, 1)}"
        )
        if r.family == OVERALL:
            lines.append("")
    lines.extend(_versus([r for r in rows if r.family == OVERALL]))
    lines.append(
        "paper (real greenhouse, i7): "
        + "; ".join(
            f"{f.name} plan {f.plan_time_s:.2f} s, cycle {f.cycle_time_s:.2f} s, {f.nodes} nodes, "
            f"{100 * f.success_rate:.2f} %"
            for f in PAPER_TABLE1.values()
        )
    )
    return "\n".join(lines)


def _versus(rows: Sequence[Summary]) -> list[str]:
    """OPS against each baseline: how many times faster it plans, how its trajectories compare."""
    ops = next((r for r in rows if r.planner == "ops"), None)
    if ops is None:
        return []
    lines = []
    for r in rows:
        if r is ops:
            continue
        faster = r.plan_time_median_s / ops.plan_time_median_s if ops.plan_time_median_s > 0 else math.nan
        faster_cpu = r.plan_cpu_median_s / ops.plan_cpu_median_s if ops.plan_cpu_median_s > 0 else math.nan
        lines.append(
            f"ops vs {r.planner}: plan time {faster:.1f}x faster (medians; CPU {faster_cpu:.1f}x); "
            f"feasible planned {_percent(ops.feasible_rate)} vs {_percent(r.feasible_rate)}; "
            f"trajectory {ops.trajectory_mean_s:.2f} vs {r.trajectory_mean_s:.2f} s (means), "
            f"floor {ops.cycle_floor_mean_s:.2f} vs {r.cycle_floor_mean_s:.2f} s"
        )
    return lines


def write_csv(path: Path, rows: Sequence[Summary] | Sequence[RunRecord]) -> None:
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

    planned = {p: [r for r in records if r.planner == p and r.success] for p in planners}
    asked = {p: [r for r in records if r.planner == p and math.isfinite(r.plan_time_s)] for p in planners}
    labels = [p for p in planners if planned[p]]
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4.5))
    if labels:
        left.boxplot([[1000 * r.plan_time_s for r in asked[p]] for p in labels], tick_labels=labels)
        right.boxplot([[r.cycle_time_s for r in planned[p]] for p in labels], tick_labels=labels)
    left.set_yscale("log")
    left.set_ylabel("plan time (ms), every scene asked")
    left.set_title("Plan time")
    right.set_ylabel("cycle time (s): trajectory + planning")
    right.set_title("Cycle time of successful picks")
    for axis in (left, right):
        axis.grid(True, axis="y", alpha=0.3)
    scenes = len({r.scene_seed for r in records})
    figure.suptitle(f"harvestd bench: {scenes} simulated scenes")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _percent(rate: float) -> str:
    return "-" if math.isnan(rate) else f"{100 * rate:5.1f}%"


def _finite(values: Sequence[float]) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    return array[np.isfinite(array)]


def _stat(function: Callable[[np.ndarray], SupportsFloat], values: np.ndarray) -> float:
    return float(function(values)) if values.size else math.nan


def _f(value: float, width: int, digits: int) -> str:
    return f"{'-':>{width}}" if math.isnan(value) else f"{value:>{width}.{digits}f}"
