"""The ChArUco board of `[calibration]`: its OpenCV model, its inner corners found in a colour frame, its pose.

OpenCV's board frame: the origin at the pattern's first outer corner, x along its first row of squares, y
along its first column, z into the board (the printed face looks along -z). The detected corners are
undistorted with the frame's own intrinsics and distortion model (`harvestd.vision.deproject.undistort`,
librealsense's rules), so the pose is solved on ideal pinhole pixels whatever model the camera reports;
reprojection errors are in those pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from harvestd.config import CalibrationConfig
from harvestd.control.transforms import homogeneous
from harvestd.drivers.camera import CameraIntrinsics, RgbdFrame
from harvestd.errors import CalibrationError
from harvestd.vision.deproject import undistort

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class BoardView:
    """The board's inner corners found in one frame, and the board's pose in the camera's optical frame."""

    ids: IntArray  # (n,) corner ids
    points: FloatArray  # (n, 3) the corners in the board frame
    pixels: FloatArray  # (n, 2) where they were found, ideal pinhole pixels (distortion removed)
    matrix: FloatArray  # (3, 3) the pinhole camera matrix of those pixels
    camera_from_board: FloatArray  # (4, 4)

    def reprojection_px(self, camera_from_board: FloatArray) -> float:
        """RMS distance (pixels) between the corners found and where `camera_from_board` puts them."""
        camera = self.points @ camera_from_board[:3, :3].T + camera_from_board[:3, 3]
        projected = camera @ self.matrix.T
        projected = projected[:, :2] / projected[:, 2:]
        return float(np.sqrt(np.mean(np.sum((projected - self.pixels) ** 2, axis=1))))


class ChArUcoBoard:
    """The configured ChArUco board: `find` it in a frame; its size and corners for planning the views."""

    def __init__(self, calibration: CalibrationConfig) -> None:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, calibration.board_dictionary))
        squares_x, squares_y = calibration.board_squares
        self.board = cv2.aruco.CharucoBoard(
            (squares_x, squares_y), calibration.board_square, calibration.board_marker, dictionary
        )
        self.size = (squares_x * calibration.board_square, squares_y * calibration.board_square)
        self.min_corners = calibration.min_corners
        self.corners = np.asarray(self.board.getChessboardCorners(), dtype=float).reshape(-1, 3)  # by corner id
        self._detector = cv2.aruco.CharucoDetector(self.board)

    @property
    def outline(self) -> FloatArray:
        """(4, 3) the pattern's outer corners in the board frame."""
        w, h = self.size
        return np.array([[0.0, 0.0, 0.0], [w, 0.0, 0.0], [w, h, 0.0], [0.0, h, 0.0]])

    @property
    def centre(self) -> FloatArray:
        """The pattern's centre in the board frame."""
        return np.array([self.size[0] / 2.0, self.size[1] / 2.0, 0.0])

    def image(self, pixels_per_metre: float) -> NDArray[np.uint8]:
        """The pattern as printed (grey levels, no margin), `pixels_per_metre` on the board."""
        w, h = (round(side * pixels_per_metre) for side in self.size)
        return np.asarray(self.board.generateImage((w, h), marginSize=0, borderBits=1), dtype=np.uint8)

    def find(self, frame: RgbdFrame) -> BoardView | str:
        """The board's corners and pose in a colour frame, or why it is not seen there."""
        grey = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY)
        corners, ids, _, markers = self._detector.detectBoard(grey)
        found = 0 if ids is None else len(ids)
        if found < self.min_corners:
            markers_found = 0 if markers is None else len(markers)
            return (
                f"board not seen ({found} corners, {markers_found} markers; "
                f"calibration.min_corners = {self.min_corners})"
            )
        if self.board.checkCharucoCornersCollinear(ids):
            return f"board not seen: its {found} corners found lie on one line"
        index = np.asarray(ids, dtype=np.int64).reshape(-1)
        points = self.corners[index]
        pixels = _ideal_pixels(frame.intrinsics, np.asarray(corners, dtype=float).reshape(-1, 2))
        matrix = frame.intrinsics.matrix
        ok, rvec, tvec = cv2.solvePnP(points, pixels, matrix, None, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return "board not seen: no pose fits its corners"
        rvec, tvec = cv2.solvePnPRefineLM(points, pixels, matrix, None, rvec, tvec)
        pose = homogeneous(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
        return BoardView(index, points, pixels, matrix, pose)


def _ideal_pixels(intrinsics: CameraIntrinsics, pixels: FloatArray) -> FloatArray:
    """Pixels with the lens distortion taken out: where a pinhole camera of the same K would see them."""
    try:
        normalised = undistort(intrinsics, pixels)
    except ValueError as exc:
        raise CalibrationError(f"camera: {exc}") from None
    return normalised * (intrinsics.fx, intrinsics.fy) + (intrinsics.ppx, intrinsics.ppy)
