"""The calibration's run: poses planned, the arm powered up and homed, driven to each pose, a view at each.

At each pose, once `moveJoint` has brought the arm to rest there, the controller's TCP pose (`getTcpPose`)
is read and the board looked for in a colour frame taken after the rest (the first frame after it may have
been exposed while the arm still moved). A pose where the board is not seen is said and passed over; once
so many have been passed over that `calibration.min_poses` cannot be reached the run stops. The arm goes
home at the end, whatever the views gave; a controller failing on the way stops it where it is.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from harvestd.calibration.board import BoardView, ChArUcoBoard
from harvestd.calibration.hand_eye import HandEyeResult, Sample, solve_hand_eye
from harvestd.calibration.setup import configured_mounts
from harvestd.calibration.views import plan_poses
from harvestd.config import Config
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.transforms import pose_to_matrix
from harvestd.drivers.aubo_rpc import AuboRpcClient
from harvestd.drivers.aubo_types import AuboConnectionError, AuboError
from harvestd.drivers.camera import Camera, RgbdFrame
from harvestd.errors import CalibrationError, ControllerError

FloatArray = NDArray[np.float64]
POWER_UP_TIMEOUT_S = 30.0
FRAMES_AFTER_REST = 2  # the view is the second frame read once the arm is at rest


@dataclass(frozen=True)
class Skipped:
    """A pose whose view did not count, and why."""

    pose: int
    reason: str


@dataclass(frozen=True, eq=False)
class CalibrationRun:
    result: HandEyeResult
    planned: int  # poses planned
    visited: int  # poses driven to
    skipped: tuple[Skipped, ...]


async def run_calibration(config: Config, camera: Camera, say: Callable[[str], None]) -> CalibrationRun:
    """Plan, drive and look, then solve (`CalibrationError` for views that cannot give a true answer)."""
    calibration = config.calibration
    board = ChArUcoBoard(calibration)
    intrinsics = (await _frame_at_rest(camera, config)).intrinsics
    kinematics = ArmKinematics.from_config(config)
    plan = plan_poses(config, kinematics, configured_mounts(config), board, intrinsics)
    say(f"{len(plan.poses)} poses planned ({plan.tried} views tried), {calibration.setup}")
    samples: list[Sample] = []
    skipped: list[Skipped] = []
    arm = await _bring_up(config, say)
    try:
        await _home(arm, config)
        for pose, q in enumerate(plan.poses, 1):
            await _move(arm, q, config)
            base_from_flange = pose_to_matrix(await arm.tcp_pose())
            found = board.find(await _frame_at_rest(camera, config))
            if isinstance(found, BoardView):
                samples.append(Sample(pose, base_from_flange, found))
                say(f"pose {pose}/{len(plan.poses)}: {len(found.ids)} corners, board {_distance(found):.3f} m away")
            else:
                skipped.append(Skipped(pose, found))
                say(f"pose {pose}/{len(plan.poses)}: {found}")
            if len(samples) + len(plan.poses) - pose < calibration.min_poses:
                break
        await _home(arm, config)
    except AuboError as exc:
        raise ControllerError(f"calibration stopped: {exc}") from None
    finally:
        await arm.close()
    visited = len(samples) + len(skipped)
    if not samples:
        raise CalibrationError(
            f"board not seen in any of the {visited} poses driven to: is it mounted as calibration.setup and "
            f"calibration.board_* say, and is it that board? (the last pose: {skipped[-1].reason})"
        )
    if len(samples) < calibration.min_poses:
        raise CalibrationError(
            f"too few poses: the board was seen in {len(samples)} of the {visited} poses driven to, "
            f"{calibration.min_poses} needed (calibration.min_poses)"
        )
    result = solve_hand_eye(samples, calibration.setup, calibration)
    return CalibrationRun(result, len(plan.poses), visited, tuple(skipped))


async def _bring_up(config: Config, say: Callable[[str], None]) -> AuboRpcClient:
    """Connected to the controller of `arm.*`, the configured robot there, powered up (`ControllerError` if not)."""
    arm = AuboRpcClient.from_config(config.arm)
    try:
        await arm.connect_with_retries(config.arm.connect_retries)
    except AuboConnectionError as exc:
        raise ControllerError(str(exc)) from None
    try:
        names = await arm.robot_names()
        if config.arm.robot_name not in names:
            raise ControllerError(
                f"{arm.address}: no robot {config.arm.robot_name!r} (arm.robot_name); the controller has {list(names)}"
            )
        modes = await arm.power_up(POWER_UP_TIMEOUT_S)
    except AuboError as exc:
        await arm.close()
        raise ControllerError(f"arm start-up failed: {exc}") from None
    except ControllerError:
        await arm.close()
        raise
    say(f"connected to {arm.address}, robot {config.arm.robot_name}, powered up: {' -> '.join(modes)}")
    return arm


async def _home(arm: AuboRpcClient, config: Config) -> None:
    await arm.home(
        np.radians(config.arm.home_deg), speed=config.arm.home_speed, acceleration=config.arm.home_acceleration
    )


async def _frame_at_rest(camera: Camera, config: Config) -> RgbdFrame:
    frame = None
    for _ in range(FRAMES_AFTER_REST):
        frame = await asyncio.to_thread(camera.read, config.camera.frame_timeout_s)
    assert frame is not None
    return frame


async def _move(arm: AuboRpcClient, q: FloatArray, config: Config) -> None:
    """moveJoint to `q` at the homing speed, and wait for the arm to rest there (with `home`'s allowance of time)."""
    speed, acceleration = config.arm.home_speed, config.arm.home_acceleration
    distance = float(np.max(np.abs(q - await arm.joint_positions())))
    await arm.move_joint_and_wait(q, acceleration, speed, 5.0 + 2.0 * (distance / speed + 2.0 * speed / acceleration))


def _distance(view: BoardView) -> float:
    """How far the centre of the corners seen is from the camera, m."""
    pose = view.camera_from_board
    return float(np.linalg.norm(pose[:3, :3] @ view.points.mean(axis=0) + pose[:3, 3]))
