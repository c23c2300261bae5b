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
from harvestd.control.retiming import _simplify
from harvestd.control.time_parameterization import limit_violation
from harvestd.streamable import make_streamable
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


def test_the_retimed_path_keeps_as_clear_of_the_modelled_stems_as_the_controller(both):
    kin = ArmKinematics.from_config(CONFIG)
    capsules = RobotCapsules.from_tool_config(CONFIG.tool)
    stems = StemObstacles(both[True][1].stems)
    for phase in ("approach", "retract", "place"):
        walked, retimed = both[False][2].trajectory, both[True][2].trajectory
        floor = min(
            CONFIG.controller.retime_clearance,
            clearance(kin, walked.q[np.array(walked.phase) == phase], stems, capsules, phase != "approach").min(),
        )
        rows = np.array(retimed.phase) == phase
        assert clearance(kin, retimed.q[rows], stems, capsules, phase != "approach").min() >= floor
