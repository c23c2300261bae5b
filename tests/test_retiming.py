"""The controller's path re-timed at the joint limits: the same path, the same phases, shorter, streamable."""

from __future__ import annotations

import dataclasses
from itertools import pairwise

import numpy as np
import pytest

from harvestd.config import Config
from harvestd.control.collision import RobotCapsules, StemObstacles, clearance
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimits
from harvestd.control.ops import OpsPlanner
from harvestd.control.pick_plan import plan_pick_ops
from harvestd.control.retiming import RowFront, _simplify, retime
from harvestd.control.time_parameterization import limit_violation
from harvestd.servo.stream_check import make_streamable
from harvestd.vision.point_cloud import CropBox
from sim_drivers.greenhouse import pick_scene

CONFIG = Config()
LIMITS = JointLimits.from_arm_config(CONFIG.arm)
SEED = 2  # a greenhouse scene OPS picks, with stems near the approach


def with_retime(on: bool) -> Config:
    return dataclasses.replace(CONFIG, controller=dataclasses.replace(CONFIG.controller, retime=on))


@pytest.fixture(scope="module")
def both():
    """The same pick with the controller's own timing and re-timed."""
    planner = OpsPlanner(CONFIG)
    scene = pick_scene(SEED, CONFIG)
    plans = {}
    for on in (False, True):
        plan, ops, result = plan_pick_ops(
            scene.cloud, scene.pick_point, scene.q_init, scene.place_point, with_retime(on), planner
        )
        assert plan.ok, plan.reason
        plans[on] = (plan, ops, result)
    return plans


def test_simplify_keeps_every_sample_within_the_tolerance():
    t = np.linspace(0.0, 1.0, 400)[:, None]
    q = np.hstack([np.sin(3 * t + k) * (1 + k / 3) for k in range(6)])
    for tolerance in (0.002, 0.05):
        kept = _simplify(q, tolerance)
        assert kept[0] == 0 and kept[-1] == len(q) - 1 and kept == sorted(kept)
        assert len(kept) < len(q) / 4
        for lo, hi in pairwise(kept):
            chord = q[hi] - q[lo]
            inner = q[lo : hi + 1] - q[lo]
            s = np.clip(inner @ chord / (chord @ chord), 0.0, 1.0)
            assert np.linalg.norm(inner - s[:, None] * chord, axis=1).max() <= tolerance + 1e-12
    assert len(_simplify(q, 0.002)) > len(_simplify(q, 0.05))


def test_the_retimed_pick_is_shorter_and_keeps_start_pick_and_place(both):
    (slow, _, slow_result), (fast, _, fast_result) = both[False], both[True]
    assert fast.duration_s < 0.9 * slow.duration_s
    a, b = slow_result.trajectory, fast_result.trajectory
    assert np.array_equal(a.q[0], b.q[0]) and np.allclose(a.q[-1], b.q[-1], atol=1e-9)
    cut_a = np.flatnonzero(np.array(a.phase) == "cut")
    cut_b = np.flatnonzero(np.array(b.phase) == "cut")
    assert len(cut_b) == len(cut_a) == round(CONFIG.tool.cut_dwell_s / b.dt)
    assert np.allclose(b.q[cut_b], a.q[cut_a[-1]], atol=1e-9)  # the dwell holds where the controller stopped
    order = [p for i, p in enumerate(b.phase) if i == 0 or p != b.phase[i - 1]]
    assert order == ["approach", "cut", "retract", "place"]


def test_the_retimed_pick_runs_at_the_limits_and_the_servo_loop_can_send_it(both):
    slow, fast = both[False][2].trajectory, both[True][2].trajectory
    assert limit_violation(fast.q, fast.dt, LIMITS) is None
    speed = np.abs(np.diff(fast.q, axis=0)) / fast.dt / np.asarray(LIMITS.max_velocity)
    assert speed.max() > 0.95  # a joint at its speed limit
    # The worker slows a stream until the servo loop's limiter sends it unchanged (the controller's own is
    # slowed too): the re-timed one must still be faster once slowed.
    streams = [make_streamable(t.q, t.phase, t.dt, LIMITS) for t in (slow, fast)]
    assert streams[0] is not None and streams[1] is not None
    assert len(streams[1].q) < 0.95 * len(streams[0].q)


def _with_steps(q: np.ndarray, per_step: int = 16) -> np.ndarray:
    """The samples and the straight steps between them, `per_step` points each: the path the arm walked."""
    t = np.linspace(0.0, 1.0, per_step, endpoint=False)
    return np.concatenate(
        [(q[:-1, None, :] + t[None, :, None] * np.diff(q, axis=0)[:, None, :]).reshape(-1, 6), q[-1:]]
    )


def test_the_retimed_path_keeps_as_clear_of_the_modelled_stems_as_the_controller(both):
    kin = ArmKinematics.from_config(CONFIG)
    capsules = RobotCapsules.from_tool_config(CONFIG.tool)
    stems = StemObstacles(both[True][1].stems)
    walked, retimed = both[False][2].trajectory, both[True][2].trajectory
    for phase in ("approach", "retract", "place"):
        rows = np.flatnonzero(np.isin(walked.phase, (phase, "cut") if phase == "approach" else (phase,)))
        path = _with_steps(walked.q[max(rows[0] - 1, 0) : rows[-1] + 1])
        floor = min(
            CONFIG.controller.retime_clearance, clearance(kin, path, stems, capsules, phase != "approach").min()
        )
        timed = retimed.q[np.array(retimed.phase) == phase]
        assert clearance(kin, timed, stems, capsules, phase != "approach").min() >= floor - 5e-5  # the steps' sampling


def _staged_pick(
    start: np.ndarray, vias: list[np.ndarray], pick: np.ndarray, joint_space_move: bool
) -> tuple[np.ndarray, list[str], list[bool], list[int]]:
    """A pick: a move from `start` through `vias` to `pick`, one joint group after another as the controller
    follows OPS's free-space vias (joint-space or not), the cut, a short retract. Stops at the pick and the end."""
    corners = [start, *vias, pick]
    legs = [np.linspace(a, b, 80)[1:] for a, b in pairwise(corners)]
    approach = np.concatenate([start[None], *legs])
    end = pick + np.array([0.0, -0.1, 0.05, 0.0, 0.0, 0.0])
    q = np.concatenate([approach, np.repeat(pick[None], 62, axis=0), np.linspace(pick, end, 40)[1:]])
    n = len(approach)
    phase = ["approach"] * n + ["cut"] * 62 + ["retract"] * 39
    joint_space = [joint_space_move] * n + [False] * 101
    return q, phase, joint_space, [n - 1 + 62, len(q) - 1]


def _retime_without_stems(pick, row_front=None):
    c = CONFIG.controller
    return retime(
        *pick[:3], pick[3], LIMITS, 0.008, 0.5, c.retime_path_tolerance, 0.0, 0.0, c.retime_clearance,
        StemObstacles([]), row_front, ArmKinematics.from_config(CONFIG), RobotCapsules.from_tool_config(CONFIG.tool),
    )  # fmt: skip


START = np.array([0.8, -0.3, 1.2, -1.0, 0.5, 0.0])
CORNER = START + np.array([-0.9, 0.0, 0.0, 0.0, 0.0, 0.0])  # the base turned, then the shoulder
PICK = CORNER + np.array([0.0, 0.5, 0.0, 0.0, 0.0, 0.0])


def test_a_joint_space_move_goes_straight_past_its_vias_where_free_and_a_cartesian_one_keeps_them():
    straight = _retime_without_stems(_staged_pick(START, [CORNER], PICK, True))
    kept = _retime_without_stems(_staged_pick(START, [CORNER], PICK, False))
    # No blends (radius 0): kept, the corner is an exact stop; gone straight past, it is far off.
    assert np.min(np.linalg.norm(kept.q - CORNER, axis=1)) < 1e-9
    assert np.min(np.linalg.norm(straight.q - CORNER, axis=1)) > 0.2
    assert straight.duration_s < kept.duration_s - 0.2
    assert limit_violation(straight.q, straight.dt, LIMITS) is None


def test_outside_the_crop_box_the_retimed_path_stays_in_front_of_the_row():
    """Folding the arm up to turn the base keeps it in front of a row front that turning it outstretched,
    straight, would cross: that shortcut is refused."""
    start, goal = np.array([-0.6, 0.6, 1.2, -1.57, -1.57, 0.0]), np.array([-2.4, 0.6, 1.2, -1.57, -1.57, 0.0])
    folded = [start * [1, 0, 0, 1, 1, 1], goal * [1, 0, 0, 1, 1, 1]]
    pick = _staged_pick(start, folded, goal, True)
    kin, capsules = ArmKinematics.from_config(CONFIG), RobotCapsules.from_tool_config(CONFIG.tool)

    def lowest(q: np.ndarray) -> float:
        """The lowest y of any capsule's surface (no crop box anywhere near)."""
        a, b = capsules.segments(kin.frame_poses_batch(q), False)
        return float((np.concatenate((a, b), axis=1)[..., 1] - np.tile(capsules.radii(False), 2)).min())

    row = RowFront(lowest(pick[0]) - 0.005, CropBox(np.array([9.9, 9.9, -0.1]), np.array([10.1, 10.1, 0.1])), -10.0)
    assert lowest(_retime_without_stems(pick).q) < row.y  # the shortcut crosses it
    fenced = _retime_without_stems(pick, row)
    assert lowest(fenced.q) >= row.y - 1e-9
    assert limit_violation(fenced.q, fenced.dt, LIMITS) is None
