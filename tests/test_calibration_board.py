"""The ChArUco board: drawn into simulated frames, found there by `ChArUcoBoard.find` at the pose it was drawn at.

The simulated board must be true to the millimetre for the calibration test to mean anything: its pose as
found matches the pose it was drawn at to a fraction of a millimetre and a few hundredths of a degree, at
every distance and tilt the calibration uses, and through the RealSense driver's pyrealsense2 path as well.
A board seen from behind, hidden behind something nearer, or not in the cell at all is not found; the
simulated cell camera draws it where the simulated arm holds it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from harvestd.calibration.board import BoardView, ChArUcoBoard
from harvestd.calibration.setup import configured_mounts
from harvestd.config import Config
from harvestd.control.transforms import homogeneous, invert, pose_to_matrix
from harvestd.drivers.camera import RgbdFrame
from harvestd.drivers.realsense import RealSenseCamera
from sim_drivers.arcs import SimArcsThread, SimArmParams
from sim_drivers.arcs.arm_model import ArmModel
from sim_drivers.board_render import LABEL_BOARD, PrintedBoard, draw_board
from sim_drivers.cell_camera import SimulatedCellCamera
from sim_drivers.d415 import d415_intrinsics
from sim_drivers.greenhouse import generate_greenhouse
from sim_drivers.render import CameraView, Render
from sim_drivers.rs_software import record_clip

CONFIG = Config()
INTRINSICS = d415_intrinsics()
BOARD = ChArUcoBoard(CONFIG.calibration)
PRINTED = PrintedBoard.of(BOARD)
BACKGROUND = 120
HOLDING = np.radians([47.0, 0.0, 79.0, -68.0, 76.0, -10.0])  # the board in the gripper before the default camera


def blank(depth: float = 0.0) -> Render:
    """A grey wall at `depth` (0: nothing there at all)."""
    h, w = INTRINSICS.height, INTRINSICS.width
    return Render(
        color=np.full((h, w, 3), BACKGROUND, np.uint8),
        depth=np.full((h, w), depth, np.float32),
        label=np.zeros((h, w), np.int32),
    )


def frame_of(render: Render) -> RgbdFrame:
    depth = np.rint(render.depth * 1000).astype(np.uint16)
    return RgbdFrame(render.color, depth, 0.001, INTRINSICS, 0.0, 0, 0.0)


def board_at(distance: float, tilt: tuple[float, float, float], offset: tuple[float, float] = (0.0, 0.0)):
    """camera_from_board with the board's centre `distance` ahead (plus `offset` across), turned by `tilt` (deg)."""
    R = Rotation.from_euler("xyz", tilt, degrees=True).as_matrix()
    centre = np.array([*offset, distance])
    return homogeneous(R, centre - R @ BOARD.centre)


def errors(found: BoardView, truth: np.ndarray) -> tuple[float, float]:
    """(mm at the board's centre, deg) between the pose found and the truth."""
    c = BOARD.centre
    mm = np.linalg.norm(
        (found.camera_from_board[:3, :3] - truth[:3, :3]) @ c + found.camera_from_board[:3, 3] - truth[:3, 3]
    )
    deg = math.degrees(Rotation.from_matrix(truth[:3, :3].T @ found.camera_from_board[:3, :3]).magnitude())
    return float(mm) * 1e3, deg


@pytest.mark.parametrize(
    ("distance", "tilt", "offset"),
    [
        (0.3, (0.0, 0.0, 0.0), (0.0, 0.0)),
        (0.45, (25.0, -10.0, 20.0), (0.05, -0.03)),
        (0.4, (-15.0, 25.0, -90.0), (-0.04, 0.02)),
    ],
)
def test_a_drawn_board_is_found_where_it_was_drawn(distance, tilt, offset):
    truth = board_at(distance, tilt, offset)
    found = BOARD.find(frame_of(draw_board(blank(), INTRINSICS, truth, PRINTED)))
    assert isinstance(found, BoardView), found
    assert len(found.ids) == len(BOARD.corners)  # every inner corner
    mm, deg = errors(found, truth)
    assert mm < 0.5 and deg < 0.1
    assert found.reprojection_px(truth) < 0.3


def test_the_board_has_depth_and_hides_what_is_behind_it():
    truth = board_at(0.4, (0.0, 0.0, 0.0))
    render = draw_board(blank(depth=2.0), INTRINSICS, truth, PRINTED)
    centre = np.rint(INTRINSICS.matrix @ (truth[:3, :3] @ BOARD.centre + truth[:3, 3]) / 0.4).astype(int)
    assert render.depth[centre[1], centre[0]] == pytest.approx(0.4, abs=1e-4)
    assert render.label[centre[1], centre[0]] == LABEL_BOARD
    assert render.depth[0, 0] == 2.0 and render.label[0, 0] == 0


def test_a_board_behind_something_nearer_or_seen_from_its_back_is_not_found():
    truth = board_at(0.4, (0.0, 0.0, 0.0))
    hidden = BOARD.find(frame_of(draw_board(blank(depth=0.3), INTRINSICS, truth, PRINTED)))
    assert isinstance(hidden, str) and hidden.startswith("board not seen (0 corners")
    back = board_at(0.4, (0.0, 180.0, 0.0))
    assert isinstance(BOARD.find(frame_of(draw_board(blank(), INTRINSICS, back, PRINTED))), str)


def test_the_cell_camera_draws_the_board_where_the_simulated_arm_holds_it():
    """The camera reads the arm's joints from the controller: the board found is at FK(q) and the mount."""
    q = HOLDING
    sim = SimArcsThread(arm=SimArmParams(initial_q=tuple(q)))
    host, port = sim.start()
    try:
        camera_truth = configured_mounts(CONFIG).camera @ homogeneous(np.eye(3), (0.01, -0.02, 0.0))
        xyz, quat = camera_truth[:3, 3], Rotation.from_matrix(camera_truth[:3, :3]).as_quat()
        config = dataclasses.replace(
            CONFIG,
            arm=dataclasses.replace(CONFIG.arm, host=host, port=port),
            sim=dataclasses.replace(CONFIG.sim, board=True, camera_xyz=tuple(xyz), camera_quat_xyzw=tuple(quat)),
        )
        camera = SimulatedCellCamera(config)
        camera.connect()
        try:
            found = BOARD.find(camera.read())
        finally:
            camera.disconnect()
    finally:
        sim.stop()
    flange = pose_to_matrix(ArmModel(CONFIG.arm.model, 0).flange_pose(q))
    truth = invert(camera_truth) @ flange @ configured_mounts(CONFIG).board
    assert isinstance(found, BoardView), found
    mm, deg = errors(found, truth)
    assert mm < 0.5 and deg < 0.1


def test_no_board_in_the_cell_is_no_board_in_the_frame():
    sim = SimArcsThread(arm=SimArmParams(initial_q=tuple(HOLDING)))
    host, port = sim.start()
    try:
        config = dataclasses.replace(CONFIG, arm=dataclasses.replace(CONFIG.arm, host=host, port=port))
        with SimulatedCellCamera(config) as camera:
            found = BOARD.find(camera.read())
    finally:
        sim.stop()
    assert isinstance(found, str) and found.startswith("board not seen")


def test_the_board_is_found_where_it_is_through_the_realsense_driver(tmp_path):
    """The same frames through librealsense: a software D415's recording, played back by `RealSenseCamera`
    (a real pipeline, its colour intrinsics and distortion as the device reports them)."""
    base_from_camera = configured_mounts(CONFIG).camera
    truth = board_at(0.38, (20.0, -15.0, 30.0), (0.03, -0.02))
    base_from_board = base_from_camera @ truth

    def with_board(render: Render, view: CameraView) -> Render:
        return draw_board(render, view.intrinsics, invert(view.base_from_camera) @ base_from_board, PRINTED)

    clip = record_clip(tmp_path / "board.db3", generate_greenhouse(1), CONFIG.camera, frames=3, draw=with_board)
    camera = RealSenseCamera(CONFIG.camera, playback=clip.path)
    camera.connect()
    try:
        frame = camera.read(timeout=3.0)
    finally:
        camera.disconnect()
    assert frame.intrinsics.model == "brown_conrady" and frame.intrinsics.coeffs == pytest.approx(INTRINSICS.coeffs)
    found = BOARD.find(frame)
    assert isinstance(found, BoardView), found
    mm, deg = errors(found, truth)
    assert mm < 0.5 and deg < 0.1
