"""The simulated cell's truth: where the camera really is, and where the calibration board really sits.

The configuration says where they are meant to be (`harvestd.calibration.setup.configured_mounts`); `[sim]`
may put them elsewhere (`sim.camera_*`, `sim.board_*`), as a real camera is never mounted exactly where the
configuration says. The simulated cameras image the cell from this truth, and `calibrate --sim` measures
its error against it. `sim.board` says whether the board is in the cell at all.
"""

from __future__ import annotations

import dataclasses

from harvestd.calibration.setup import Mounts, configured_mounts, from_xyz_quat, to_xyz_quat
from harvestd.config import CameraConfig, Config


def true_mounts(config: Config) -> Mounts:
    """The camera's and the board's true mounts: `sim.*` where given, else as configured."""
    mounts = configured_mounts(config)
    sim = config.sim
    camera = from_xyz_quat(sim.camera_xyz, sim.camera_quat_xyzw) if sim.camera_xyz else mounts.camera
    board = from_xyz_quat(sim.board_xyz, sim.board_quat_xyzw) if sim.board_xyz else mounts.board
    return Mounts(mounts.setup, camera, board)


def true_camera_config(config: Config) -> CameraConfig:
    """`config.camera` with a camera fixed on the cart where it truly is (as configured with eye_in_hand)."""
    if config.calibration.setup != "eye_to_hand" or not config.sim.camera_xyz:
        return config.camera
    xyz, quat = to_xyz_quat(true_mounts(config).camera)
    return dataclasses.replace(config.camera, base_from_camera_xyz=xyz, base_from_camera_quat_xyzw=quat)
