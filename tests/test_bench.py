"""`harvestd bench`: the truth's judge, the report per scene family, and a small end-to-end run."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from harvestd.benchmarking.checks import cycle_floor
from harvestd.benchmarking.report import OVERALL, RunRecord, Summary, format_table, summarize
from harvestd.benchmarking.truth.judge import TruthJudge
from harvestd.cli import main as cli_main
from harvestd.commands.bench import parse_planners
from harvestd.config import Config
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimits
from harvestd.control.time_parameterization import minimum_duration
from harvestd.control.transforms import approach_axis, approach_pose, homogeneous, rot_x
from harvestd.errors import HarvestdError
from harvestd.vision.stems import StemCurve

CONFIG = Config()
KINEMATICS = ArmKinematics.from_config(CONFIG)
JUDGE = TruthJudge(CONFIG)
PICK = np.array([0.05, -0.55, 0.25])
THETA = 0.2
GROUND = -0.8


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
    check = JUDGE.check(q, phase, far, GROUND, PICK, PICK)
    assert check.success, check.reason
    assert check.pick_error_m < 1e-6 and check.approach_tilt_deg < 1e-4
    assert check.min_clearance_m > 0.0 and not check.collided


def test_judge_flags_a_trajectory_that_clips_a_stem(q_pick: np.ndarray) -> None:
    through_gripper = PICK - 0.12 * approach_axis(THETA)  # halfway along the gripper
    q, phase = still_pick(q_pick)
    check = JUDGE.check(q, phase, [vertical_stem(through_gripper[0], through_gripper[1])], GROUND, PICK)
    assert not check.success and check.collided
    assert check.min_clearance_m < 0.0
    assert check.reason.startswith("touches a stem or the ground during approach")


def test_judge_counts_the_truss_only_once_it_is_held(q_pick: np.ndarray) -> None:
    # A stem 5 cm beside the TCP: clear of the gripper (3 cm) but inside the truss (6 cm) hanging under it.
    side = np.cross(approach_axis(THETA), [0.0, 0.0, 1.0])
    stem = vertical_stem(*(PICK + 0.05 * side)[:2])
    q, phase = still_pick(q_pick)
    before = JUDGE.check(q[:4], phase[:4], [stem], GROUND, PICK)
    assert before.success, before.reason
    after = JUDGE.check(q, phase, [stem], GROUND, PICK)
    assert after.collided and after.reason.startswith("touches a stem or the ground during retract")


def test_judge_sees_a_stem_between_two_samples(q_pick: np.ndarray) -> None:
    # Two samples 0.4 rad apart in the base joint: the gripper sweeps an arc; a stem on the arc between them
    # is clear of both samples.
    swung = q_pick + np.array([0.4, 0.0, 0.0, 0.0, 0.0, 0.0])
    middle = KINEMATICS.fk(q_pick + np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0]))
    tip = middle[:3, 3] - 0.1 * middle[:3, 2]
    stem = vertical_stem(tip[0], tip[1])
    q = np.vstack([np.repeat(q_pick[None], 4, axis=0), swung[None]])
    phase = ["approach", "cut", "cut", "retract", "retract"]
    assert JUDGE.check(q[[1, 4]], ["cut", "retract"], [stem], GROUND, PICK).collided
    assert TruthJudge(CONFIG).check(q, phase, [stem], GROUND, PICK).collided


def test_judge_rejects_a_cut_off_the_pick_point_or_tilted_or_a_truss_not_in_the_bin(q_pick: np.ndarray) -> None:
    q, phase = still_pick(q_pick)
    missed = JUDGE.check(q, phase, [], GROUND, PICK + np.array([0.0, 0.0, 0.006]))
    assert not missed.success and "mm from the pick point" in missed.reason
    tilted_pose = approach_pose(PICK, THETA) @ homogeneous(rot_x(math.radians(5.0)), np.zeros(3))
    tilted = KINEMATICS.ik(tilted_pose, q_pick)[0]
    q_tilted, _ = still_pick(tilted)
    check = JUDGE.check(q_tilted, phase, [], GROUND, PICK)
    assert not check.success and "from horizontal" in check.reason
    assert check.approach_tilt_deg == pytest.approx(5.0, abs=0.5)
    no_cut = JUDGE.check(q, ["approach"] * len(q), [], GROUND, PICK)
    assert not no_cut.success and no_cut.reason == "the trajectory has no cut"
    elsewhere = JUDGE.check(q, phase, [], GROUND, PICK, PICK + np.array([0.0, 0.1, 0.0]))
    assert not elsewhere.success and elsewhere.reason == "ends 100 mm from the place point"


def test_judge_takes_the_tool_either_way_up(q_pick: np.ndarray) -> None:
    up = KINEMATICS.ik(approach_pose(PICK, THETA, y_up=True), q_pick)
    assert len(up)
    q, phase = still_pick(up[0])
    check = JUDGE.check(q, phase, [], GROUND, PICK)
    assert check.success and check.approach_tilt_deg < 1e-4


def record(planner: str, seed: int, family: str, truth: str, success: bool, planned: bool = True, **more) -> RunRecord:
    fields = dict(
        planner=planner,
        scene_seed=seed,
        family=family,
        truth=truth,
        truth_reason="",
        planned=planned,
        success=success,
        reason="" if success else "x",
        plan_time_s=0.01,
        cycle_time_s=8.0 if planned else math.nan,
        trajectory_s=7.0 if planned else math.nan,
        nodes=5 if planned else 0,
        min_clearance_m=0.01 if planned else math.nan,
        pick_error_m=0.0,
        approach_tilt_deg=0.0,
        collided=False,
    )
    fields.update(more)
    return RunRecord(**fields)  # type: ignore[arg-type]


def test_summary_counts_each_truth_apart_per_family_and_overall() -> None:
    records = [
        record("ops", 1, "open", "feasible", True, plan_time_s=0.010, trajectory_s=3.0, cycle_time_s=3.1),
        record("ops", 2, "open", "feasible", False, planned=False, plan_time_s=0.2),
        record("ops", 3, "blocked", "infeasible", False, planned=False, plan_time_s=0.001),
        record("ops", 4, "blocked", "infeasible", False, planned=True, collided=True, plan_time_s=0.03),
        record("ops", 5, "open", "unsettled", True, plan_time_s=0.02, trajectory_s=5.0, cycle_time_s=5.1),
    ]
    rows = summarize(records, ["ops"])
    assert [r.family for r in rows] == ["open", "blocked", OVERALL]
    open_, blocked, overall = rows
    assert (open_.feasible, open_.feasible_planned, open_.unsettled, open_.unsettled_planned) == (2, 1, 1, 1)
    assert (blocked.infeasible, blocked.infeasible_refused, blocked.collisions) == (2, 1, 1)
    assert overall.feasible_rate == pytest.approx(0.5) and overall.refused_rate == pytest.approx(0.5)
    assert overall.plan_time_median_s == pytest.approx(0.02)  # over every scene asked, refusals too
    assert overall.trajectory_mean_s == pytest.approx(4.0)  # over the successful picks only
    table = format_table(rows)
    assert "1/2  50.0%" in table and "unsettled" in table and "12.51" in table


def test_summary_sets_ops_against_each_baseline() -> None:
    records = [
        record("ops", 1, "open", "feasible", True, plan_time_s=0.010, trajectory_s=3.0, cycle_floor_s=2.0),
        record("rrtconnect", 1, "open", "feasible", True, plan_time_s=1.0, trajectory_s=4.0, cycle_floor_s=2.5),
    ]
    table = format_table(summarize(records, ["ops", "rrtconnect"]))
    assert "ops vs rrtconnect: plan time 100.0x faster" in table
    assert "feasible planned 100.0% vs 100.0%; trajectory 3.00 vs 4.00 s (means), floor 2.00 vs 2.50 s" in table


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
    argv = ["bench", "--config", str(config), "--scenes", "2", "--seed", "9", "--planners", "ops,rrtconnect"]
    cache = tmp_path / "truth"
    assert cli_main([*argv, "--out", str(out), "--workers", "2", "--truth-cache", str(cache)]) == 0
    captured = capsys.readouterr()
    assert "scene 1/2" in captured.err and "scene 2/2" in captured.err
    lines = captured.out.strip().splitlines()
    assert lines[0].startswith("planner") and lines[2].startswith("ops") and "rrtconnect" in captured.out
    assert len(list(cache.glob("*.json"))) == 2  # the truth of each scene, kept for the next run

    with (out / "table.csv").open() as stream:
        table = list(csv.DictReader(stream))
    assert [(row["planner"], row["family"]) for row in table] == [
        (p, f) for p in ("ops", "rrtconnect") for f in ("open", "stem_in_front", OVERALL)
    ]
    assert set(table[0]) == {f.name for f in Summary.__dataclass_fields__.values()}
    assert [row["scenes"] for row in table] == ["1", "1", "2"] * 2
    with (out / "runs.csv").open() as stream:
        runs = list(csv.DictReader(stream))
    assert sorted((r["planner"], r["scene_seed"]) for r in runs) == sorted(
        (p, s) for p in ("ops", "rrtconnect") for s in ("9", "10")
    )
    assert {r["truth"] for r in runs} <= {"feasible", "infeasible", "unsettled"}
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
