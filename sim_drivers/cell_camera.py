"""The simulated D415 in the simulated cell: the greenhouse, and the calibration board where the arm has it.

A `SimulatedD415` that asks the controller where the arm is at every frame (`getJointPositions` on a
connection of its own: a real camera needs no controller to see the board, a simulated one does) and images
the cell from its truth (`sim_drivers.cell`): the board in the gripper (eye_to_hand) or on the cart with the
camera on the flange (eye_in_hand), when `sim.board` puts one in the cell. The arm itself is not drawn.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from harvestd.calibration.board import ChArUcoBoard
from harvestd.config import Config
from harvestd.control.transforms import invert, pose_to_matrix
from harvestd.drivers.aubo_sync import AuboSyncClient
from harvestd.drivers.aubo_types import AuboError
from harvestd.drivers.camera import CameraNotConnectedError
from sim_drivers.arcs.arm_model import ArmModel
from sim_drivers.board_render import PrintedBoard, draw_board
from sim_drivers.cell import true_camera_config, true_mounts
from sim_drivers.d415 import SimulatedD415
from sim_drivers.greenhouse import generate_greenhouse
from sim_drivers.render import CameraView, Render, Scene

FloatArray = NDArray[np.float64]


class SimulatedCellCamera(SimulatedD415):
    """The camera contract over the simulated cell, the arm's joints read from the controller of `arm.*`."""

    def __init__(self, config: Config) -> None:
        greenhouse = generate_greenhouse(config.scene.seed, config.scene.trusses, config)
        super().__init__(greenhouse, true_camera_config(config), config.scene.seed)
        self.mounts = true_mounts(config)
        self.board = PrintedBoard.of(ChArUcoBoard(config.calibration)) if config.sim.board else None
        self._controller = AuboSyncClient.from_config(config.arm, config.arm.call_timeout_s)
        self._arm = ArmModel(config.arm.model, calibration_seed=0)
        self._scene: tuple[tuple[bytes, frozenset[int]], Render] | None = None

    def connect(self) -> None:
        if not self._controller.is_connected:
            try:
                self._controller.connect()
            except AuboError as exc:
                raise CameraNotConnectedError(f"simulated D415: cannot see the arm: {exc}") from None
        super().connect()

    def disconnect(self) -> None:
        super().disconnect()
        self._controller.close()

    def render(self) -> Render:
        """The cell as the camera sees it now: the greenhouse from where the camera is, the board where it is."""
        try:
            q = self._controller.joint_positions()
        except AuboError as exc:
            raise CameraNotConnectedError(f"simulated D415: cannot see the arm: {exc}") from None
        flange = pose_to_matrix(self._arm.flange_pose(q))
        camera = self.mounts.base_from_camera(flange)
        render = self._greenhouse_from(camera)
        if self.board is None:
            return render
        camera_from_board = invert(camera) @ self.mounts.base_from_board(flange)
        return draw_board(render, self.view.intrinsics, camera_from_board, self.board)

    def _greenhouse_from(self, camera: FloatArray) -> Render:
        """The greenhouse rendered from `camera` (base_from_camera), kept while the camera stays there."""
        key = (camera.tobytes(), self.greenhouse.picked)
        if self._scene is None or self._scene[0] != key:
            self._scene = (key, Scene(self.greenhouse, CameraView(self.view.intrinsics, camera)).render())
        return self._scene[1]
