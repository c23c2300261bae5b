"""The rollout (limits, phases, the pick pose) and `harvestd plan` end to end: scene file in, plan file out."""

from __future__ import annotations

import dataclasses
import json
import math
import typing

import numpy as np
import pytest
from stem_scenes import sample_cloud, stem

from harvestd.cli import main
from harvestd.config import ArmConfig, Config
from harvestd.control.collision import RobotCapsules, StemObstacles, clearance
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimits
from harvestd.control.pick_plan import plan_pick_ops
from harvestd.control.rollout import trajectory_clearance
from harvestd.errors import SceneError
from harvestd.plan_file import ROBOT_MODELS, parse_scene
from harvestd.servo.stream_check import make_streamable
from sim_drivers.greenhouse import pick_scene

CONFIG = Config()
PICK = np.array([0.05, -0.52, 0.25])
STEMS = [stem(0.05, -0.61, lean=(0.05, 0.02)), stem(-0.12, -0.57, lean=(0.1, 0.0)), stem(0.2, -0.6, radius=0.006)]
PLAN_KEYS = {"ok", "reason", "planner", "plan_time_s", "stems", "subspace", "q_pick", "nodes", "trajectory",
             "cycle_time_s", "rollout_time_s"}  # fmt: skip


def scene_json(pick=PICK, **extra) -> dict:
    cloud = sample_cloud(STEMS, (pick[2] - 0.3, pick[2] + 0.3), per_metre=5000, seed=3)
    data = {
        "version": 1,
        "robot": "aubo_i3",
        "q_init": np.radians(CONFIG.arm.home_deg).tolist(),
        "pick_point": list(pick),
        "place_point": list(CONFIG.planner.place_point),
        "cloud": np.round(cloud, 5).tolist(),
    }
    data.update(extra)
    return data


@pytest.fixture(scope="module")
def rolled_out():
    data = scene_json()
    return plan_pick_ops(np.array(data["cloud"]), PICK, np.array(data["q_init"]), None, CONFIG)


def test_the_rollout_respects_every_limit(rolled_out):
    plan, _, result = rolled_out
    assert plan.ok, plan.reason
    q, dt = result.trajectory.q, result.trajectory.dt
    limits = JointLimits.for_plans(CONFIG)  # a little inside the arm's: the servo loop's limiter has room
    assert limits.max_jerk[0] < JointLimits.from_arm_config(CONFIG.arm).max_jerk[0]
    assert dt == pytest.approx(0.008)
    assert np.all(q >= np.asarray(limits.lower)) and np.all(q <= np.asarray(limits.upper))
    qd = np.diff(q, axis=0) / dt
    qdd = np.diff(qd, axis=0) / dt
    qddd = np.diff(qdd, axis=0) / dt
    assert np.all(np.abs(qd) <= np.asarray(limits.max_velocity) * (1 + 1e-6))
    assert np.all(np.abs(qdd) <= np.asarray(limits.max_acceleration) * 1.01)
    assert np.all(np.abs(qddd) <= np.asarray(limits.max_jerk) * 1.01)
    assert np.all(np.abs(qd[-1]) < 1e-3)  # at rest at the end


def test_the_servo_loop_sends_the_rollout_unslowed(rolled_out):
    _, _, result = rolled_out
    trajectory = result.trajectory
    stream = make_streamable(
        trajectory.q, tuple(trajectory.phase), trajectory.dt, JointLimits.from_arm_config(CONFIG.arm)
    )
    assert stream is not None and stream.scale == 1.0
    assert np.array_equal(stream.q, trajectory.q)


def test_the_rollout_reaches_the_pick_pose_cuts_and_places(rolled_out):
    plan, ops, result = rolled_out
    kin = ArmKinematics.from_config(CONFIG)
    phases = list(result.trajectory.phase)
    order = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert order == ["approach", "cut", "retract", "place"]
    cut = np.flatnonzero(np.array(phases) == "cut")
    assert len(cut) == round(CONFIG.tool.cut_dwell_s / 0.008)
    for i in cut[[0, -1]]:
        T = kin.fk(result.trajectory.q[i])
        assert np.linalg.norm(T[:3, 3] - PICK) <= CONFIG.controller.pick_position_tolerance + 1e-5
        assert abs(math.degrees(math.asin(T[2, 2]))) < 2.0  # the approach axis is horizontal
    assert np.allclose(kin.fk(result.trajectory.q[-1])[:3, 3], CONFIG.planner.place_point, atol=0.003)
    assert result.trajectory.holding_truss().tolist() == [p in ("retract", "place") for p in phases]
    clear = trajectory_clearance(
        result.trajectory, kin, StemObstacles(ops.stems), RobotCapsules.from_tool_config(CONFIG.tool)
    )
    assert clear.min() > 0.0
    assert plan.cycle_time_s == pytest.approx(plan.duration_s + plan.plan_time_s)
    assert plan.duration_s == pytest.approx((len(phases) - 1) * 0.008)
    assert plan.q_pick == ops.chosen.q and plan.nodes == 1 + len(ops.waypoints)


def write(tmp_path, data, name="scene.json"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def test_harvestd_plan_writes_the_plan_file(tmp_path):
    scene = write(tmp_path, scene_json())
    out = tmp_path / "plan.json"
    assert main(["plan", str(scene), "-o", str(out)]) == 0
    plan = json.loads(out.read_text())
    assert set(plan) == PLAN_KEYS
    assert plan["ok"] is True and plan["reason"] is None and plan["planner"] == "ops"
    assert 0.0 < plan["plan_time_s"] < plan["cycle_time_s"]
    assert plan["stems"] and all(
        len(s["coef_x"]) == 5 and len(s["coef_y"]) == 5 and len(s["z_range"]) == 2 for s in plan["stems"]
    )
    sub = plan["subspace"]
    assert isinstance(sub["index"], int) and sub["theta_range"][0] <= sub["theta"] <= sub["theta_range"][1]
    assert len(plan["q_pick"]) == 6 and plan["nodes"] >= 5
    trajectory = plan["trajectory"]
    assert trajectory["dt"] == 0.008
    assert len(trajectory["q"]) == len(trajectory["phase"]) > 100
    assert all(len(q) == 6 for q in trajectory["q"])
    assert set(trajectory["phase"]) == {"approach", "cut", "retract", "place"}
    duration = (len(trajectory["q"]) - 1) * trajectory["dt"]
    assert plan["cycle_time_s"] == pytest.approx(duration + plan["plan_time_s"])
    assert np.allclose(trajectory["q"][0], np.radians(CONFIG.arm.home_deg))


def test_harvestd_plan_to_standard_output_with_defaults_for_robot_and_place(tmp_path, capsys):
    data = scene_json(extra_key="ignored")
    del data["robot"], data["place_point"]
    assert main(["plan", str(write(tmp_path, data))]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["ok"] is True
    kin = ArmKinematics.from_config(CONFIG)
    assert np.allclose(kin.fk(plan["trajectory"]["q"][-1])[:3, 3], CONFIG.planner.place_point, atol=0.003)


def test_an_unreachable_pick_point_is_a_refusal_with_exit_0(tmp_path):
    out = tmp_path / "plan.json"
    assert main(["plan", str(write(tmp_path, scene_json(pick=np.array([0.0, -1.6, 0.3])))), "-o", str(out)]) == 0
    plan = json.loads(out.read_text())
    assert plan["ok"] is False and "W_U" in plan["reason"]
    assert plan["trajectory"] is None and plan["q_pick"] is None and plan["cycle_time_s"] is None


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: "{not json", "not valid JSON"),
        (lambda d: {k: v for k, v in d.items() if k != "pick_point"}, "missing key 'pick_point'"),
        (lambda d: {**d, "q_init": [0, 0, 0, 0, 0]}, "q_init: expected a list of 6 finite numbers"),
        (lambda d: {**d, "pick_point": [0, "a", 0]}, "pick_point: expected a list of 3 finite numbers"),
        (lambda d: json.dumps(d).replace(json.dumps(d["cloud"][5]), "[0.1, NaN, 0.2]"), "NaN is not a number"),
        (lambda d: {**d, "cloud": [[0.0, 0.1]]}, "cloud[0]: expected [x, y, z]"),
        (lambda d: {**d, "cloud": 5}, "cloud: expected a list"),
        (lambda d: {**d, "robot": "aubo_i13"}, 'robot: unknown model "aubo_i13"'),
        (lambda d: {**d, "version": 2}, "version: expected 1, got 2"),
        (lambda d: [1, 2], "expected a JSON object"),
    ],
)
def test_bad_scene_files_are_one_line_errors_with_exit_2(tmp_path, capsys, mutate, message):
    path = write(tmp_path, mutate(scene_json()))
    assert main(["plan", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and str(path) in err


@pytest.mark.parametrize(("joint", "degrees"), [(2, 190.0), (5, -176.5)])
def test_a_start_pose_outside_the_joint_limits_is_refused_as_such(tmp_path, capsys, joint, degrees):
    q_init = np.radians(CONFIG.arm.home_deg)
    q_init[joint - 1] = math.radians(degrees)
    path = write(tmp_path, scene_json(q_init=q_init.tolist()))
    assert main(["plan", str(path), "-o", str(tmp_path / "plan.json")]) == 2
    assert capsys.readouterr().err == (
        f"{path}: q_init: joint {joint} at {degrees:.1f} deg is outside its limits [-175, 175] deg "
        "(arm.joint_lower_limit_deg, arm.joint_upper_limit_deg)\n"
    )
    assert not (tmp_path / "plan.json").exists()


def test_a_start_pose_at_a_joint_limit_is_a_start_pose(tmp_path, capsys):
    config = tmp_path / "config.toml"
    config.write_text("[arm]\njoint_upper_limit_deg = [175, 175, 175, 175, 175, 60]\n")
    q_init = np.radians(CONFIG.arm.home_deg)
    q_init[5] = round(math.radians(60.0), 6)  # as written in a scene file: a little past the limit, by rounding
    path = write(tmp_path, scene_json(q_init=q_init.tolist()))
    assert main(["plan", "--config", str(config), str(path), "-o", str(tmp_path / "plan.json")]) == 0, (
        capsys.readouterr().err
    )


def test_a_missing_scene_file_is_exit_2(tmp_path, capsys):
    assert main(["plan", str(tmp_path / "nowhere.json")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_a_scene_accepts_every_model_the_configuration_does():
    assert typing.get_args(typing.get_type_hints(ArmConfig)["model"]) == ROBOT_MODELS


def test_parse_scene_keeps_the_values():
    data = scene_json()
    scene = parse_scene(json.dumps(data))
    assert scene.robot == "aubo_i3" and scene.cloud.shape == (len(data["cloud"]), 3)
    assert np.allclose(scene.pick_point, PICK) and np.allclose(scene.place_point, CONFIG.planner.place_point)
    with pytest.raises(SceneError):
        parse_scene(json.dumps({**data, "q_init": [0, 0, 0, 0, 0, float("inf")]}).replace("Infinity", "1e999"))


def test_a_greenhouse_pick_end_to_end_clear_of_the_true_stems(tmp_path):
    scene = pick_scene(3)
    out = tmp_path / "plan.json"
    assert main(["plan", str(write(tmp_path, scene.to_scene_json())), "-o", str(out)]) == 0
    plan = json.loads(out.read_text())
    assert plan["ok"], plan["reason"]
    kin = ArmKinematics.from_config(CONFIG)
    q = np.array(plan["trajectory"]["q"])
    held = np.isin(plan["trajectory"]["phase"], ["retract", "place"])
    truth = clearance(kin, q, StemObstacles(scene.greenhouse.stems), RobotCapsules.from_tool_config(CONFIG.tool), held)
    assert truth.min() > 0.0


def test_the_arm_comes_to_rest_at_the_entry_and_keeps_to_the_approach_line():
    """The free-space move ends at the entry at rest, so the straight approach starts on its line: arriving
    with the transfer's speed (the limiter lagging a braking command: 0.52 rad/s here), the TCP left the line
    by 9 cm on seed 3 of the simulated greenhouse and a wrist joint ran to its limit. Here the controller
    keeps within 6 mm of the line either way; the bound guards against the excursion."""
    config = Config()
    config = dataclasses.replace(config, controller=dataclasses.replace(config.controller, retime=False))
    data = scene_json()
    plan, ops, result = plan_pick_ops(np.array(data["cloud"]), PICK, np.array(data["q_init"]), None, config)
    assert plan.ok, plan.reason
    names = [w.name for w in ops.waypoints]
    entry, pick = ops.waypoints[names.index("entry")], ops.waypoints[names.index("pick")]
    ends = np.cumsum([seconds for _, seconds in result.segments]) / result.trajectory.dt
    at_entry, at_pick = (round(float(ends[names.index(name)])) for name in ("entry", "pick"))
    q = result.trajectory.q
    assert np.abs(q[at_entry] - q[at_entry - 1]).max() / result.trajectory.dt < 0.01  # rad/s: at rest
    assert np.allclose(q[at_entry], entry.joints, atol=1e-6)
    kinematics = ArmKinematics.from_config(config)
    start, end = np.asarray(entry.position), np.asarray(pick.position)
    direction = (end - start) / np.linalg.norm(end - start)
    for sample in q[at_entry : at_pick + 1]:
        offset = kinematics.fk(sample)[:3, 3] - start
        assert np.linalg.norm(offset - (offset @ direction) * direction) < 0.01


def test_the_retimed_path_passes_the_lift_without_stopping_and_clear_of_the_true_stems():
    """The controller stops at the lift (straight up between converging stems, then out at that height);
    re-timed, the corner is blended where that keeps clear (this greenhouse scene lifts by 0.15 m)."""
    scene = pick_scene(48)
    plan, ops, _ = plan_pick_ops(scene.cloud, scene.pick_point, scene.q_init, scene.place_point, CONFIG)
    assert plan.ok, plan.reason
    assert ops.chosen.lift > 0.0
    q, phase = plan.trajectory.q, np.array(plan.trajectory.phase)
    speed = np.abs(np.diff(q, axis=0)).max(axis=1) / plan.trajectory.dt
    after_cut = int(np.flatnonzero(phase == "cut")[-1])
    assert speed[after_cut + 5 : -5].min() > 0.01  # rad/s: no rest between the cut and the place pose
    held = np.isin(phase, ["retract", "place"])
    capsules = RobotCapsules.from_tool_config(CONFIG.tool)
    truth = clearance(ArmKinematics.from_config(CONFIG), q, StemObstacles(scene.greenhouse.stems), capsules, held)
    assert truth.min() > 0.0


def test_the_last_5_cm_of_the_approach_run_along_the_approach_axis(rolled_out):
    """Where the open gripper slides onto the peduncle the stream runs straight along the approach axis: the
    controller converges onto the pick pose off it, and blending cut that further (over 40 bench scenes,
    9 mm median and up to 20 mm off within 2 cm of the pick; the blend rushed those last 5 cm in one tick)."""
    plan, _, _ = rolled_out
    q, phase = plan.trajectory.q, np.array(plan.trajectory.phase)
    kinematics = ArmKinematics.from_config(CONFIG)
    at_cut = kinematics.fk(q[int(np.flatnonzero(phase == "cut")[-1])])
    tcp = np.array([kinematics.fk(sample)[:3, 3] for sample in q[phase == "approach"]]) - at_cut[:3, 3]
    final = np.linalg.norm(tcp, axis=1) <= CONFIG.controller.retime_final_approach
    assert final.sum() > 10
    along = tcp[final] @ at_cut[:3, 2]
    assert np.all(along <= 1e-6)  # behind the pick, coming forward
    lateral = np.linalg.norm(tcp[final] - along[:, None] * at_cut[:3, 2], axis=1)
    assert lateral.max() < 0.002


@pytest.mark.parametrize(
    ("key", "point", "part"),
    [
        ("pick_point", [0.0, 0.0, 0.0], "the arm's base column"),
        ("place_point", [0.3, 0.2, -0.3], "the cart under the arm"),
        ("pick_point", [0.1, -0.5, -0.9], "the floor"),
    ],
)
def test_a_pick_or_place_point_in_the_robots_own_body_is_refused_naming_it(tmp_path, capsys, key, point, part):
    data = scene_json()
    data[key] = point
    path = write(tmp_path, data)
    assert main(["plan", str(path), "-o", str(tmp_path / "plan.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"{path}: {key}: {point} lies in {part}") and err.count("\n") == 1
    assert not (tmp_path / "plan.json").exists()


def test_a_place_point_in_the_cart_is_a_configuration_error(tmp_path, capsys):
    config = tmp_path / "config.toml"
    config.write_text("[planner]\nplace_point = [0.3, 0.2, -0.3]\n")
    assert main(["plan", "--config", str(config), str(write(tmp_path, scene_json()))]) == 2
    err = capsys.readouterr().err
    assert "planner.place_point: [0.3, 0.2, -0.3] lies in the cart under the arm" in err and err.count("\n") == 1
