"""The hand-eye set-up of `calibration.setup`: its two fixed transforms, as configured, and their config keys.

Eye-to-hand (the camera fixed on the cart, the board in the gripper): the camera is `base_from_camera`, the
board `flange_from_board`. Eye-in-hand (the camera on the arm, the board fixed in the cell): the camera is
`flange_from_camera`, the board `base_from_board`. Calibration measures both; the camera's is the result.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from harvestd.config import Config
from harvestd.control.transforms import homogeneous

FloatArray = NDArray[np.float64]
Setup = Literal["eye_to_hand", "eye_in_hand"]

CAMERA_KEY: dict[Setup, str] = {"eye_to_hand": "base_from_camera", "eye_in_hand": "flange_from_camera"}
BOARD_KEY: dict[Setup, str] = {"eye_to_hand": "board_in_flange", "eye_in_hand": "board_in_base"}


@dataclass(frozen=True, eq=False)
class Mounts:
    """Where the camera and the board are fixed: each in the base frame or the flange's, as the set-up says."""

    setup: Setup
    camera: FloatArray  # (4, 4) base_from_camera or flange_from_camera
    board: FloatArray  # (4, 4) flange_from_board or base_from_board

    def base_from_camera(self, base_from_flange: FloatArray) -> FloatArray:
        return self.camera if self.setup == "eye_to_hand" else base_from_flange @ self.camera

    def base_from_board(self, base_from_flange: FloatArray) -> FloatArray:
        return base_from_flange @ self.board if self.setup == "eye_to_hand" else self.board


def configured_mounts(config: Config) -> Mounts:
    """The mounts as the configuration gives them (`camera.*_from_camera_*`, `calibration.board_in_*`)."""
    setup = config.calibration.setup
    camera, board = CAMERA_KEY[setup], BOARD_KEY[setup]
    return Mounts(
        setup,
        from_xyz_quat(getattr(config.camera, f"{camera}_xyz"), getattr(config.camera, f"{camera}_quat_xyzw")),
        from_xyz_quat(getattr(config.calibration, f"{board}_xyz"), getattr(config.calibration, f"{board}_quat_xyzw")),
    )


def from_xyz_quat(xyz: ArrayLike, quat_xyzw: ArrayLike) -> FloatArray:
    """The 4x4 transform of a translation and a unit quaternion (x, y, z, w), as the configuration writes them."""
    return homogeneous(Rotation.from_quat(np.asarray(quat_xyzw, dtype=float)).as_matrix(), xyz)


def to_xyz_quat(T: FloatArray, like: ArrayLike = (0.0, 0.0, 0.0, 1.0)) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Translation and unit quaternion (x, y, z, w) of a transform: of the two quaternions, the one nearer `like`
    (e.g. the configured one, so that the two read alike)."""
    quat = Rotation.from_matrix(T[:3, :3]).as_quat()
    quat = -quat if float(np.dot(quat, like)) < 0 else quat
    return tuple(float(v) for v in T[:3, 3]), tuple(float(v) for v in quat)
