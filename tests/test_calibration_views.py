"""The calibration's poses: reachable, within the joint margin, the board in view, the arm clear of the plant.

Checked on the planned configurations themselves, by forward kinematics, the projection of the board
through the configured camera, and the keep-outs sampled along every move (home -> poses -> home), and
with a set of poses that turns the board enough for hand-eye.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from harvestd.calibration.board import ChArUcoBoard
from harvestd.calibration.hand_eye import rotation_spread_deg
from harvestd.calibration.setup import configured_mounts
from harvestd.calibration.views import plan_poses
from harvestd.config import Config
from harvestd.control.collision import RobotCapsules
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.transforms import invert
from harvestd.errors import CalibrationError
from harvestd.vision.deproject import project_points
from sim_drivers.d415 import d415_intrinsics

INTRINSICS = d415_intrinsics()


def configured(setup: str, **calibration: object) -> Config:
    config = Config()
    return dataclasses.replace(config, calibration=dataclasses.replace(config.calibration, setup=setup, **calibration))


@pytest.mark.parametrize("setup", ["eye_to_hand", "eye_in_hand"])
def test_every_pose_shows_the_board_and_keeps_the_arm_clear(setup):
    config = configured(setup)
    kinematics, board, mounts = (
        ArmKinematics.from_config(config),
        ChArUcoBoard(config.calibration),
        configured_mounts(config),
    )
    plan = plan_poses(config, kinematics, mounts, board, INTRINSICS)
    assert len(plan.poses) == config.calibration.poses
    margin = math.radians(config.planner.joint_margin_deg)
    home = np.radians(config.arm.home_deg)
    capsules = RobotCapsules.from_tool_config(config.tool)
    path = [home, *plan.poses, home]
    for q in plan.poses:
        assert np.all(q >= kinematics.lower + margin) and np.all(q <= kinematics.upper - margin)
        flange = kinematics.fk_flange(q)
        seen = invert(mounts.base_from_camera(flange)) @ mounts.base_from_board(flange)
        distance = np.linalg.norm(seen[:3, :3] @ board.centre + seen[:3, 3])
        near, far = config.calibration.distance
        assert near - 1e-9 <= distance <= far + 1e-9
        uv = project_points(INTRINSICS, board.outline @ seen[:3, :3].T + seen[:3, 3])
        assert np.all(uv >= 0) and np.all(uv <= (INTRINSICS.width - 1, INTRINSICS.height - 1))
    for start, end in itertools.pairwise(path):  # every move, finely sampled, keeps the arm and board clear
        q = start + np.linspace(0.0, 1.0, 200)[1:, None] * (end - start)
        frames = kinematics.frame_poses_batch(q)
        a, b = capsules.segments(frames, holding_truss=False)
        points = np.concatenate((a, b), axis=1)
        radius = np.concatenate((capsules.radii(False), capsules.radii(False)))
        if setup == "eye_to_hand":
            boards = frames[:, 6] @ mounts.board
            corners = board.outline @ np.swapaxes(boards[:, :3, :3], 1, 2) + boards[:, None, :3, 3]
            points, radius = np.concatenate((points, corners), axis=1), np.concatenate((radius, np.zeros(4)))
        assert np.min(points[..., 1] - radius) > config.planner.row_front_y  # in front of the row
        assert np.min(points[..., 2] - radius) > config.planner.floor_z
        if setup == "eye_in_hand":  # above the board lying face up on the cart
            assert np.min(points[..., 2] - radius) > mounts.board[2, 3]


@pytest.mark.parametrize("setup", ["eye_to_hand", "eye_in_hand"])
def test_the_poses_turn_the_board_about_every_axis(setup):
    config = configured(setup)
    kinematics = ArmKinematics.from_config(config)
    plan = plan_poses(config, kinematics, configured_mounts(config), ChArUcoBoard(config.calibration), INTRINSICS)
    spread = rotation_spread_deg([kinematics.fk_flange(q)[:3, :3] for q in plan.poses])
    assert min(spread) > config.calibration.min_rotation_deg


def test_a_board_the_arm_cannot_show_the_camera_is_refused_before_the_arm_moves():
    config = dataclasses.replace(Config(), planner=dataclasses.replace(Config().planner, row_front_y=0.5))  # a wall
    with pytest.raises(CalibrationError, match=r"^only 0 of 60 views keep the board in view and the arm within reach"):
        plan_poses(
            config,
            ArmKinematics.from_config(config),
            configured_mounts(config),
            ChArUcoBoard(config.calibration),
            INTRINSICS,
        )
