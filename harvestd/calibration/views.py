"""The arm poses of a calibration: the board in the camera's view at each, the arm clear of the plant.

View k puts the board's centre `calibration.distance` from the camera (spread over the range), within
`calibration.spread` of the half field of view from the image centre (a golden-angle spiral), its face
towards the camera but turned `calibration.tilt_deg` about an in-plane axis and rolled about its normal, both
changing from view to view, so that the poses turn the board about every axis, as hand-eye needs. The
configured mounts (`setup.configured_mounts`; rough ones do) make each view a flange pose, and inverse
kinematics its joint configurations, for the view as it is and rolled by a half and a quarter turn: of those
that fit, on home's branch (the shoulder not turned round, neither elbow nor wrist flipped: no sweeping
moves), the one that moves the arm least from home is taken; where none fits, the next view is tried.

A configuration is taken when it keeps `planner.joint_margin_deg` inside the joint limits, the board inside
the image, and the arm (`RobotCapsules`) and the board in the gripper `calibration.clearance` in front of the
row (`planner.row_front_y`), above the floor (`planner.floor_z`) and, with the board on the cart
(eye_in_hand), on its printed side, there and along the straight joint-space moves (`moveJoint`) to it from
the previous pose and from it back home.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from harvestd.calibration.board import ChArUcoBoard
from harvestd.calibration.setup import Mounts
from harvestd.config import Config
from harvestd.control.collision import RobotCapsules
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.transforms import homogeneous, invert, rot_z
from harvestd.drivers.camera import CameraIntrinsics
from harvestd.errors import CalibrationError
from harvestd.vision.deproject import project_points

FloatArray = NDArray[np.float64]

MOVE_STEP_RAD = 0.05  # samples of a joint-space move checked, as the planner's transfers are
VIEWS_PER_POSE = 4  # views tried for each pose wanted before giving up
ROLLS = (0.0, math.pi, math.pi / 2.0, -math.pi / 2.0)
GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))
# The R2 low-discrepancy sequence in three dimensions (distance, tilt axis, roll): 1 / g**k, g**4 = g + 1.
_G = 1.2207440846057596
R2 = (1.0 / _G, 1.0 / _G**2, 1.0 / _G**3)


@dataclass(frozen=True)
class KeepOut:
    """A half-space the arm stays out of: points p with `normal . p < offset` are in it."""

    normal: tuple[float, float, float]
    offset: float


@dataclass(frozen=True, eq=False)
class PosePlan:
    """The joint configurations to visit, in order, and how many views were tried for them."""

    poses: tuple[FloatArray, ...]
    tried: int


def plan_poses(
    config: Config, kinematics: ArmKinematics, mounts: Mounts, board: ChArUcoBoard, intrinsics: CameraIntrinsics
) -> PosePlan:
    """`calibration.poses` configurations (or as many as fit), starting from and returning to home."""
    planner = _Planner(config, kinematics, mounts, board, intrinsics)
    wanted = config.calibration.poses
    home = np.radians(config.arm.home_deg)
    poses: list[FloatArray] = []
    tried = 0
    for camera_from_board in board_views(config, board, intrinsics, wanted * VIEWS_PER_POSE):
        if len(poses) == wanted:
            break
        tried += 1
        q = planner.configuration(camera_from_board, poses[-1] if poses else home, home)
        if q is not None:
            poses.append(q)
    if len(poses) < config.calibration.min_poses:
        raise CalibrationError(
            f"only {len(poses)} of {tried} views keep the board in view and the arm within reach and clear of the "
            f"plant, {config.calibration.min_poses} needed (calibration.min_poses): check where camera.* and "
            f"calibration.board_* put the camera and the board, or ask less (calibration.distance, tilt_deg, spread)"
        )
    return PosePlan(tuple(poses), tried)


def board_views(config: Config, board: ChArUcoBoard, intrinsics: CameraIntrinsics, count: int) -> Iterator[FloatArray]:
    """`count` camera_from_board poses: distance, image position, tilt and roll spread as the module says."""
    calibration = config.calibration
    near, far = calibration.distance
    tilt = math.radians(calibration.tilt_deg)
    half_x = intrinsics.width / 2.0 / intrinsics.fx
    half_y = intrinsics.height / 2.0 / intrinsics.fy
    n = calibration.poses
    for k in range(count):
        radius = calibration.spread * math.sqrt(((k % n) + 0.5) / n)
        angle = k * GOLDEN_ANGLE
        along, axis_angle, roll = ((0.5 + a * k) % 1.0 for a in R2)
        direction = np.array([radius * half_x * math.cos(angle), radius * half_y * math.sin(angle), 1.0])
        direction /= np.linalg.norm(direction)
        facing = _facing(direction)
        axis = np.array([math.cos(2.0 * math.pi * axis_angle), math.sin(2.0 * math.pi * axis_angle), 0.0])
        turn = facing @ rot_z(tilt * (2.0 * roll - 1.0)) @ _about(axis, tilt)
        centre = (near + (far - near) * along) * direction
        yield homogeneous(turn, centre - turn @ board.centre)


class _Planner:
    def __init__(
        self,
        config: Config,
        kinematics: ArmKinematics,
        mounts: Mounts,
        board: ChArUcoBoard,
        intrinsics: CameraIntrinsics,
    ) -> None:
        self.kinematics = kinematics
        self.mounts = mounts
        self.board = board
        self.intrinsics = intrinsics
        self.capsules = RobotCapsules.from_tool_config(config.tool)
        self.clearance = config.calibration.clearance
        margin = math.radians(config.planner.joint_margin_deg)
        self.lower, self.upper = kinematics.lower + margin, kinematics.upper - margin
        self.keep_outs = keep_outs(config, mounts)

    def configuration(self, camera_from_board: FloatArray, previous: FloatArray, home: FloatArray) -> FloatArray | None:
        """The configuration showing the board so (or rolled) that moves the arm least from home, on home's branch,
        clear on the way from `previous` and back home; None if there is none."""
        found: list[FloatArray] = []
        for roll in ROLLS:
            view = camera_from_board @ homogeneous(rot_z(roll), (0.0, 0.0, 0.0))
            view[:3, 3] += (camera_from_board[:3, :3] - view[:3, :3]) @ self.board.centre  # rolled about its centre
            if not self._in_image(view):
                continue
            for q in self.kinematics.ik_flange(self._flange_for(view), home):
                if (
                    self._within_margin(q)
                    and _same_branch(q, home)
                    and self._clear_move(previous, q)
                    and self._clear_move(q, home)
                ):
                    found.append(q)
                    break
        return min(found, key=lambda q: float(np.max(np.abs(q - home))), default=None)

    def _flange_for(self, camera_from_board: FloatArray) -> FloatArray:
        mounts = self.mounts
        if mounts.setup == "eye_to_hand":  # base_from_camera @ camera_from_board = base_from_flange @ flange_from_board
            return mounts.camera @ camera_from_board @ invert(mounts.board)
        return mounts.board @ invert(camera_from_board) @ invert(mounts.camera)

    def _in_image(self, camera_from_board: FloatArray) -> bool:
        corners = self.board.outline @ camera_from_board[:3, :3].T + camera_from_board[:3, 3]
        if np.any(corners[:, 2] <= 0.0):
            return False
        uv = project_points(self.intrinsics, corners)
        w, h = self.intrinsics.width, self.intrinsics.height
        return bool(np.all((uv >= 0.0) & (uv <= (w - 1.0, h - 1.0))))

    def _within_margin(self, q: FloatArray) -> bool:
        return bool(np.all(q >= self.lower) and np.all(q <= self.upper))

    def _clear_move(self, start: FloatArray, end: FloatArray) -> bool:
        """The straight joint-space move keeps clear, the start (where the arm already is) aside."""
        steps = max(1, math.ceil(float(np.max(np.abs(end - start))) / MOVE_STEP_RAD))
        q = start + np.linspace(0.0, 1.0, steps + 1)[1:, None] * (end - start)
        least = clearances(self.kinematics, self.capsules, self.mounts, self.board, self.keep_outs, q)
        return bool(np.all(least >= self.clearance))


def keep_outs(config: Config, mounts: Mounts) -> tuple[KeepOut, ...]:
    """The plant (behind the row's front), the floor and, for a board on the cart, the space under its face."""
    planner = config.planner
    out = [
        KeepOut((0.0, 1.0, 0.0), planner.row_front_y),
        KeepOut((0.0, 0.0, 1.0), planner.floor_z),
    ]
    if mounts.setup == "eye_in_hand":
        x, y, z = (float(v) for v in -mounts.board[:3, 2])  # the printed face looks along the board's -z
        out.append(KeepOut((x, y, z), float(np.dot((x, y, z), mounts.board[:3, 3]))))
    return tuple(out)


def clearances(
    kinematics: ArmKinematics,
    capsules: RobotCapsules,
    mounts: Mounts,
    board: ChArUcoBoard,
    keep_outs: tuple[KeepOut, ...],
    q: FloatArray,
) -> FloatArray:
    """(n,) the least distance of the arm's capsules (and the board in the gripper) from every keep-out."""
    frames = kinematics.frame_poses_batch(q)
    a, b = capsules.segments(frames, holding_truss=False)  # (n, M, 3)
    radii = capsules.radii(holding_truss=False)
    points, pad = np.concatenate((a, b), axis=1), np.concatenate((radii, radii))
    if mounts.setup == "eye_to_hand":
        board_in_base = frames[:, 6] @ mounts.board  # (n, 4, 4)
        corners = board.outline @ np.swapaxes(board_in_base[:, :3, :3], 1, 2) + board_in_base[:, None, :3, 3]
        points, pad = np.concatenate((points, corners), axis=1), np.concatenate((pad, np.zeros(len(board.outline))))
    least = np.full(len(q), np.inf)
    for keep_out in keep_outs:
        distance = points @ np.asarray(keep_out.normal) - keep_out.offset - pad
        least = np.minimum(least, distance.min(axis=1))
    return least


def _same_branch(q: FloatArray, home: FloatArray) -> bool:
    """`q` has home's arm configuration: the shoulder turned the same way, the elbow and the wrist not flipped."""
    shoulder = math.cos(q[0] - home[0]) > 0.0
    return shoulder and q[2] * home[2] > 0.0 and math.sin(q[4]) * math.sin(home[4]) > 0.0


def _facing(direction: FloatArray) -> FloatArray:
    """The board's rotation in the camera frame with its z along `direction` and its x as level as the image's."""
    x = np.array([1.0, 0.0, 0.0]) - direction[0] * direction
    x /= np.linalg.norm(x)
    return np.column_stack((x, np.cross(direction, x), direction))


def _about(axis: FloatArray, angle: float) -> FloatArray:
    """The rotation by `angle` about the unit `axis` (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)
