"""`harvestd bench`: the ground-truth judge, the Table 1 report, and a small end-to-end run."""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from harvestd.benchmarking.checks import GroundTruthJudge, cycle_floor
from harvestd.benchmarking.report import PAPER_TABLE1, PlannerSummary, RunRecord, format_table, summarize
from harvestd.cli import main as cli_main
from harvestd.commands.bench import parse_planners
from harvestd.config import Config
from harvestd.control.collision import RobotCapsules
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimits
from harvestd.control.time_parameterization import minimum_duration
from harvestd.control.transforms import approach_axis, approach_pose, homogeneous, rot_x
from harvestd.errors import HarvestdError
from harvestd.vision.stems import StemCurve

CONFIG = Config()
KINEMATICS = ArmKinematics.from_config(CONFIG)
JUDGE = GroundTruthJudge(KINEMATICS, RobotCapsules.from_tool_config(CONFIG.tool))
PICK = np.array([0.05, -0.55, 0.25])
THETA = 0.2


def vertical_stem(x: float, y: float, radius: float = 0.008) -> StemCurve:
    return StemCurve((x, 0.0, 0.0, 0.0, 0.0), (y, 0.0, 0.0, 0.0, 0.0), (-0.8, 2.0), radius)


def still_pick(q_pick: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """A trajectory that sits at the pick pose through every phase (enough for the judge)."""
    q = np.repeat(q_pick[None, :], 8, axis=0)
    return q, ["approach", "approach", "cut", "cut", "retract", "retract", "place", "place"]


@pytest.fixture(scope="module")
def q_pick() -> np.ndarray:
    solutions = KINEMATICS.ik(approach_pose(PICK, THETA), np.radians(CONFIG.arm.home_deg))
    assert len(solutions)
    return solutions[0]


def test_judge_accepts_a_clean_pick(q_pick: np.ndarray) -> None:
    far = [vertical_stem(PICK[0] + 0.4, PICK[1] - 0.3)]
    q, phase = still_pick(q_pick)
    check = JUDGE.check(q, phase, far, PICK)
    assert check.success, check.reason
    assert check.pick_error_m < 1e-6 and check.approach_tilt_deg < 1e-6
    assert check.min_clearance_m > 0.0 and not check.collided


def test_judge_flags_a_trajectory_that_clips_a_stem(q_pick: np.ndarray) -> None:
    through_gripper = PICK - 0.12 * approach_axis(THETA)  # halfway along the gripper
    q, phase = still_pick(q_pick)
    check = JUDGE.check(q, phase, [vertical_stem(through_gripper[0], through_gripper[1])], PICK)
    assert not check.success and check.collided
    assert check.min_clearance_m < 0.0
    assert check.reason.startswith("touches a stem during approach")


def test_judge_counts_the_truss_only_once_it_is_held(q_pick: np.ndarray) -> None:
    # A stem 5 cm beside the TCP: clear of the gripper (3 cm) but inside the truss (6 cm) hanging under it.
    side = np.cross(approach_axis(THETA), [0.0, 0.0, 1.0])
    stem = vertical_stem(*(PICK + 0.05 * side)[:2])
    q, phase = still_pick(q_pick)
    before = JUDGE.check(q[:4], phase[:4], [stem], PICK)
    assert before.success, before.reason
    after = JUDGE.check(q, phase, [stem], PICK)
    assert after.collided and after.reason.startswith("touches a stem during retract")


def test_judge_rejects_a_cut_off_the_pick_point_or_tilted(q_pick: np.ndarray) -> None:
    q, phase = still_pick(q_pick)
    missed = JUDGE.check(q, phase, [], PICK + np.array([0.0, 0.0, 0.006]))
    assert not missed.success and "mm from the pick point" in missed.reason
    tilted_pose = approach_pose(PICK, THETA) @ homogeneous(rot_x(math.radians(5.0)), np.zeros(3))
    tilted = KINEMATICS.ik(tilted_pose, q_pick)[0]
    q_tilted, _ = still_pick(tilted)
    check = JUDGE.check(q_tilted, phase, [], PICK)
    assert not check.success and "from horizontal" in check.reason
    assert check.approach_tilt_deg == pytest.approx(5.0, abs=0.5)
    no_cut = JUDGE.check(q, ["approach"] * len(q), [], PICK)
    assert not no_cut.success and no_cut.reason == "the trajectory has no cut"


def record(planner: str, seed: int, success: bool, plan: float, cycle: float, nodes: int) -> RunRecord:
    return RunRecord(planner, seed, True, success, "" if success else "x", plan, cycle, nodes, 0.01, 0.0, 0.0, False)


def test_summary_takes_times_over_planned_picks_and_success_over_all_scenes() -> None:
    records = [
        record("ops", 1, True, 0.010, 8.0, 5),
        record("ops", 2, True, 0.020, 9.0, 5),
        RunRecord("ops", 3, False, False, "refused", 0.004, math.nan, 0, math.nan, math.nan, math.nan, False),
        record("rrtconnect", 1, True, 1.0, 12.0, 40),
        record("rrtconnect", 2, False, 3.0, 14.0, 60),
        record("rrtconnect", 3, True, 2.0, 13.0, 50),
    ]
    ops, rrt = summarize(records, ["ops", "rrtconnect"])
    assert (ops.scenes, ops.planned, ops.successes) == (3, 2, 2)
    assert ops.success_rate == pytest.approx(2 / 3)
    assert ops.plan_time_median_s == pytest.approx(0.015)
    assert ops.cycle_time_mean_s == pytest.approx(8.5)
    assert ops.paper_cycle_time_s == PAPER_TABLE1["ops"].cycle_time_s
    assert rrt.plan_time_median_s == pytest.approx(2.0) and rrt.nodes_mean == pytest.approx(50.0)
    assert math.isnan(rrt.paper_plan_time_s)  # the paper has no plain RRT-Connect
    table = format_table([ops, rrt])
    assert "ops" in table and "rrtconnect" in table and "12.51" in table
    assert "ops vs rrtconnect: plan time 133.3x faster (medians; CPU nanx); cycle time 34.6 % shorter (means)" in table


def test_summary_reports_the_environment_model_and_the_rollout_apart() -> None:
    timed = [
        dataclasses.replace(record("ops", 1, True, 0.010, 8.0, 5), environment_time_s=0.02, rollout_time_s=0.9),
        dataclasses.replace(record("ops", 2, True, 0.020, 9.0, 5), environment_time_s=0.04, rollout_time_s=1.1),
        dataclasses.replace(record("rrtconnect", 1, True, 1.0, 12.0, 40), environment_time_s=0.02, plan_cpu_s=0.5),
    ]
    ops, rrt = summarize(timed, ["ops", "rrtconnect"])
    assert math.isnan(ops.plan_cpu_median_s) and rrt.plan_cpu_median_s == pytest.approx(0.5)
    assert ops.environment_time_median_s == pytest.approx(0.03) and ops.rollout_time_median_s == pytest.approx(1.0)
    assert rrt.environment_time_median_s == pytest.approx(0.02) and math.isnan(rrt.rollout_time_median_s)


def test_summary_sets_each_planner_against_the_floor_of_its_picks() -> None:
    floored = [
        dataclasses.replace(record("ops", 1, True, 0.010, 8.0, 5), cycle_floor_s=6.0),
        dataclasses.replace(record("ops", 2, True, 0.020, 9.0, 5), cycle_floor_s=7.0),
        dataclasses.replace(record("rrtconnect", 1, True, 1.0, 12.0, 40), cycle_floor_s=6.0),
        dataclasses.replace(record("rrtconnect", 2, True, 1.0, 13.0, 40), cycle_floor_s=7.0),
    ]
    ops, rrt = summarize(floored, ["ops", "rrtconnect"])
    assert (ops.cycle_floor_mean_s, rrt.cycle_floor_median_s) == (pytest.approx(6.5), pytest.approx(6.5))
    table = format_table([ops, rrt])
    # 1 - 8.5 / 12.5 = 32 % shorter; a plan at the floor would be 1 - 6.5 / 12.5 = 48 % shorter.
    assert "cycle time 32.0 % shorter (means), 32.0 % (medians); any plan through its stops: at most 48.0 %" in table


def test_the_cycle_floor_is_the_rest_to_rest_optimum_through_the_start_the_cut_and_the_end(q_pick: np.ndarray) -> None:
    limits = JointLimits.for_plans(CONFIG)
    start = np.radians(CONFIG.arm.home_deg)
    q, phase = still_pick(q_pick)
    q = np.vstack([start, q, q_pick + 0.3])
    phase = ["approach", *phase, "place"]
    expected = minimum_duration(start, q_pick, limits) + 0.5 + minimum_duration(q_pick, q_pick + 0.3, limits)
    assert cycle_floor(q, phase, limits, 0.5) == pytest.approx(expected)
    assert expected > 0.5 + 2 * 0.3 / max(limits.max_velocity)
    assert math.isnan(cycle_floor(q, ["approach"] * len(q), limits, 0.5))


def test_planner_list_is_checked() -> None:
    assert parse_planners("ops, prmstar") == ("ops", "prmstar")
    for bad in ("ops,rrt", "", "ops,ops"):
        with pytest.raises(HarvestdError):
            parse_planners(bad)


FAST = """
[planner]
baseline_timeout_s = 1.0
baseline_simplify_s = 0.05
"""


def test_bench_on_two_scenes_writes_the_table_csvs_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "fast.toml"
    config.write_text(FAST)
    out = tmp_path / "results"
    argv = ["bench", "--config", str(config), "--scenes", "2", "--seed", "3", "--planners", "ops,rrtconnect"]
    assert cli_main([*argv, "--out", str(out), "--workers", "2"]) == 0
    captured = capsys.readouterr()
    assert "scene 1/2" in captured.err and "scene 2/2" in captured.err
    lines = captured.out.strip().splitlines()
    assert lines[0].startswith("planner") and lines[2].startswith("ops") and lines[3].startswith("rrtconnect")

    with (out / "table.csv").open() as stream:
        table = list(csv.DictReader(stream))
    assert [row["planner"] for row in table] == ["ops", "rrtconnect"]
    assert set(table[0]) == {f.name for f in PlannerSummary.__dataclass_fields__.values()}
    assert all(row["scenes"] == "2" for row in table)
    with (out / "runs.csv").open() as stream:
        runs = list(csv.DictReader(stream))
    assert sorted((r["planner"], r["scene_seed"]) for r in runs) == sorted(
        (p, s) for p in ("ops", "rrtconnect") for s in ("3", "4")
    )
    for run in runs:
        assert float(run["environment_time_s"]) > 0.0  # the scene's stem model, timed apart from every planner
        if run["planned"] == "True":
            assert float(run["cycle_time_s"]) > float(run["plan_time_s"]) + float(run["environment_time_s"])
            assert float(run["plan_time_s"]) > 0.0
            assert (float(run["rollout_time_s"]) > 0.0) == (run["planner"] == "ops")
            assert 0.0 < float(run["plan_cpu_s"]) < 10.0 * float(run["plan_time_s"])
            duration = float(run["cycle_time_s"]) - float(run["plan_time_s"]) - float(run["environment_time_s"])
            assert CONFIG.tool.cut_dwell_s < float(run["cycle_floor_s"]) <= duration
    png = (out / "bench.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
