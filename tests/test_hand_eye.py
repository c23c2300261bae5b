"""Hand-eye on synthetic views: the mounts recovered from consistent views, refusals for views that cannot give them.

Each view is what an exact camera would see: the board's corners projected through the true mounts and
the flange pose (pinhole pixels, as `ChArUcoBoard.find` hands them on), with and without pixel noise.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from harvestd.calibration.board import BoardView, ChArUcoBoard
from harvestd.calibration.hand_eye import Sample, rotation_spread_deg, solve_hand_eye
from harvestd.calibration.setup import Mounts, Setup, configured_mounts
from harvestd.config import Config
from harvestd.control.transforms import homogeneous, invert
from harvestd.errors import CalibrationError
from sim_drivers.d415 import d415_intrinsics

CONFIG = Config()
BOARD = ChArUcoBoard(CONFIG.calibration)
K = d415_intrinsics().matrix


def truth(setup: Setup) -> Mounts:
    """Mounts a few centimetres and degrees from the configured ones."""
    config = CONFIG if setup == "eye_to_hand" else _eye_in_hand()
    nominal = configured_mounts(config)
    nudge = homogeneous(Rotation.from_euler("xyz", [2.0, -1.5, 3.0], degrees=True).as_matrix(), (0.02, -0.01, 0.015))
    return Mounts(setup, nominal.camera @ nudge, nominal.board @ invert(nudge))


def flange_poses(setup: Setup, turns: list[tuple[float, float, float]]) -> list[np.ndarray]:
    """Flange poses that keep the board about 0.4 m before the camera, turned by `turns` (deg, board frame)."""
    mounts = truth(setup)
    poses = []
    for k, turn in enumerate(turns):
        R = Rotation.from_euler("xyz", turn, degrees=True).as_matrix()
        centre = np.array([0.03 * math.cos(k), 0.02 * math.sin(2 * k), 0.35 + 0.01 * k])
        camera_from_board = homogeneous(R, centre - R @ BOARD.centre)
        if setup == "eye_to_hand":
            poses.append(mounts.camera @ camera_from_board @ invert(mounts.board))
        else:
            poses.append(mounts.board @ invert(camera_from_board) @ invert(mounts.camera))
    return poses


def samples(setup: Setup, flanges: list[np.ndarray], noise_px: float = 0.0, seed: int = 0) -> list[Sample]:
    mounts = truth(setup)
    rng = np.random.default_rng(seed)
    out = []
    for pose, flange in enumerate(flanges, 1):
        seen = invert(mounts.base_from_camera(flange)) @ mounts.base_from_board(flange)
        camera = BOARD.corners @ seen[:3, :3].T + seen[:3, 3]
        pixels = camera @ K.T
        pixels = pixels[:, :2] / pixels[:, 2:] + rng.normal(0.0, noise_px, (len(camera), 2))
        view = BoardView(np.arange(len(camera)), BOARD.corners, pixels, K, _pnp(pixels))
        out.append(Sample(pose, flange, view))
    return out


TURNS = [
    (20.0 * math.cos(a), 20.0 * math.sin(a), 15.0 * math.sin(2 * a))
    for a in np.linspace(0, 2 * math.pi, 12, endpoint=False)
]


@pytest.mark.parametrize("setup", ["eye_to_hand", "eye_in_hand"])
def test_consistent_views_give_the_true_mounts(setup):
    result = solve_hand_eye(samples(setup, flange_poses(setup, TURNS)), setup, CONFIG.calibration)
    mounts = truth(setup)
    np.testing.assert_allclose(result.mounts.camera, mounts.camera, atol=1e-6)
    np.testing.assert_allclose(result.mounts.board, mounts.board, atol=1e-6)
    assert max(r.reprojection_px for r in result.residuals) < 1e-3
    assert [r.pose for r in result.residuals] == list(range(1, 13))


@pytest.mark.parametrize("setup", ["eye_to_hand", "eye_in_hand"])
def test_noisy_corners_give_the_mounts_within_the_goal(setup):
    result = solve_hand_eye(samples(setup, flange_poses(setup, TURNS), noise_px=0.1), setup, CONFIG.calibration)
    found, true = result.mounts.camera, truth(setup).camera
    assert np.linalg.norm(found[:3, 3] - true[:3, 3]) < 0.002
    assert math.degrees(Rotation.from_matrix(true[:3, :3].T @ found[:3, :3]).magnitude()) < 0.2
    assert 0.03 < np.median([r.reprojection_px for r in result.residuals]) < 0.3  # the noise shows in the residuals


def test_two_views_are_too_few():
    with pytest.raises(CalibrationError, match=r"^too few poses: 2 with the board seen, hand-eye needs 3$"):
        solve_hand_eye(
            samples("eye_to_hand", flange_poses("eye_to_hand", TURNS[:2])), "eye_to_hand", CONFIG.calibration
        )


@pytest.mark.parametrize(
    "turns",
    [
        [(0.0, 0.0, 0.0)] * 12,  # the board only moved, never turned
        [(0.0, 0.0, a) for a in np.linspace(-40.0, 40.0, 12)],  # turned about its normal only
        [(a, 0.0, 0.0) for a in np.linspace(-30.0, 30.0, 12)],  # tilted about one axis only
    ],
)
def test_rotations_about_fewer_than_two_axes_are_refused(turns):
    with pytest.raises(CalibrationError, match=r"^degenerate rotations: the poses turn the board \d+\.\d deg") as info:
        solve_hand_eye(samples("eye_to_hand", flange_poses("eye_to_hand", turns)), "eye_to_hand", CONFIG.calibration)
    assert "\n" not in str(info.value)


def test_a_pose_that_disagrees_with_the_others_is_refused_by_number():
    flanges = flange_poses("eye_to_hand", TURNS)
    views = samples("eye_to_hand", flanges)
    views[6] = Sample(7, flanges[6] @ homogeneous(np.eye(3), (0.01, 0.0, 0.0)), views[6].view)  # the board slipped
    with pytest.raises(CalibrationError, match=r"^the poses disagree: pose 7's board corners reproject"):
        solve_hand_eye(views, "eye_to_hand", CONFIG.calibration)


def test_rotation_spread_is_the_rms_turn_about_each_principal_axis():
    about_x = [Rotation.from_euler("x", a, degrees=True).as_matrix() for a in (-10.0, 10.0)]
    assert rotation_spread_deg(about_x) == pytest.approx((10.0, 0.0, 0.0), abs=1e-9)


def _pnp(pixels: np.ndarray) -> np.ndarray:
    ok, rvec, tvec = cv2.solvePnP(BOARD.corners, pixels, K, None, flags=cv2.SOLVEPNP_IPPE)
    assert ok
    return homogeneous(cv2.Rodrigues(rvec)[0], tvec.reshape(3))


def _eye_in_hand() -> Config:
    return dataclasses.replace(CONFIG, calibration=dataclasses.replace(CONFIG.calibration, setup="eye_in_hand"))
