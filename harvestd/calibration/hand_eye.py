"""Hand-eye calibration from the views of a calibration: `cv2.calibrateHandEye`, residuals, and the refusals.

With `G_i` the gripper's motion of pose i (the flange pose for eye-in-hand, its inverse for eye-to-hand)
and `A_i` the board seen from the camera, `G_i X A_i = Y` for the camera's mount X and the board's Y
(`setup.Mounts`): OpenCV's AX = XB in its eye-in-hand form, which an eye-to-hand cell reaches by inverting
the flange poses. X comes from `cv2.calibrateHandEye` (Park and Martin's method), Y is the mean of the
`G_i X A_i`. Each pose's residual is how far the board the result predicts (`X^-1 G_i^-1 Y`) lies from the
board the camera saw: in millimetres at the centre of the corners seen, in degrees, and in pixels over them.

A result is refused, never returned wrong, when there are too few views (three at the very least), when the
poses turn the board about fewer than two axes (`calibration.min_rotation_deg`: AX = XB then leaves part
of X undetermined), or when a pose's corners reproject worse than `calibration.max_residual_px` (the board
moved in the gripper, a TCP pose is off).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from harvestd.calibration.board import BoardView
from harvestd.calibration.setup import Mounts, Setup
from harvestd.config import CalibrationConfig
from harvestd.control.transforms import homogeneous, invert
from harvestd.errors import CalibrationError

FloatArray = NDArray[np.float64]
MIN_VIEWS = 3  # AX = XB needs two motions, with rotations about different axes


@dataclass(frozen=True, eq=False)
class Sample:
    """One pose of a calibration: the flange where the controller says it is, the board where the camera sees it."""

    pose: int  # 1-based, in the order driven
    base_from_flange: FloatArray
    view: BoardView


@dataclass(frozen=True)
class Residual:
    """How far one pose's board, as the result predicts it, lies from the board the camera saw."""

    pose: int
    corners: int
    translation_mm: float
    rotation_deg: float
    reprojection_px: float


@dataclass(frozen=True, eq=False)
class HandEyeResult:
    mounts: Mounts  # the camera's (the result) and the board's
    residuals: tuple[Residual, ...]
    rotation_spread_deg: tuple[float, float, float]  # RMS turn of the poses about their principal axes


def solve_hand_eye(samples: list[Sample], setup: Setup, calibration: CalibrationConfig) -> HandEyeResult:
    """X and Y from the samples, checked: `CalibrationError` rather than a result the views do not support."""
    if len(samples) < MIN_VIEWS:
        raise CalibrationError(f"too few poses: {len(samples)} with the board seen, hand-eye needs {MIN_VIEWS}")
    motions = [s.base_from_flange if setup == "eye_in_hand" else invert(s.base_from_flange) for s in samples]
    spread = rotation_spread_deg([g[:3, :3] for g in motions])
    if spread[1] < calibration.min_rotation_deg:
        raise CalibrationError(
            f"degenerate rotations: the poses turn the board {spread[1]:.1f} deg (RMS) about a second axis, "
            f"{calibration.min_rotation_deg:g} needed (calibration.min_rotation_deg): raise calibration.tilt_deg"
        )
    seen = [s.view.camera_from_board for s in samples]
    rotation, translation = cv2.calibrateHandEye(
        [g[:3, :3] for g in motions],
        [g[:3, 3] for g in motions],
        [a[:3, :3] for a in seen],
        [a[:3, 3] for a in seen],
        method=cv2.CALIB_HAND_EYE_PARK,
    )
    X = homogeneous(rotation, np.asarray(translation).reshape(3))
    Y = _mean_transform([g @ X @ a for g, a in zip(motions, seen, strict=True)])
    residuals = tuple(_residual(s, invert(X) @ invert(g) @ Y) for s, g in zip(samples, motions, strict=True))
    worst = max(residuals, key=lambda r: r.reprojection_px)
    if worst.reprojection_px > calibration.max_residual_px:
        raise CalibrationError(
            f"the poses disagree: pose {worst.pose}'s board corners reproject {worst.reprojection_px:.1f} px from "
            f"where the result puts them (calibration.max_residual_px = {calibration.max_residual_px:g}): "
            f"the board moved in its mount, or the controller's TCP poses are off"
        )
    return HandEyeResult(Mounts(setup, X, Y), residuals, spread)


def rotation_spread_deg(rotations: list[FloatArray]) -> tuple[float, float, float]:
    """RMS angles (deg, largest first) of the rotations about their mean, along their principal axes."""
    mean = _mean_rotation(rotations)
    turns = Rotation.from_matrix(np.array([mean.T @ R for R in rotations])).as_rotvec()
    spread = np.linalg.svd(turns, compute_uv=False) / math.sqrt(len(rotations))
    a, b, c = (math.degrees(float(v)) for v in np.pad(spread, (0, 3 - len(spread))))
    return a, b, c


def _residual(sample: Sample, predicted: FloatArray) -> Residual:
    seen = sample.view.camera_from_board
    centre = sample.view.points.mean(axis=0)
    offset = (predicted[:3, :3] - seen[:3, :3]) @ centre + predicted[:3, 3] - seen[:3, 3]
    turn = Rotation.from_matrix(predicted[:3, :3].T @ seen[:3, :3]).magnitude()
    return Residual(
        pose=sample.pose,
        corners=len(sample.view.ids),
        translation_mm=float(np.linalg.norm(offset)) * 1e3,
        rotation_deg=math.degrees(float(turn)),
        reprojection_px=sample.view.reprojection_px(predicted),
    )


def _mean_rotation(rotations: list[FloatArray]) -> FloatArray:
    """The rotation nearest the rotations' arithmetic mean (the chordal L2 mean)."""
    u, _, vt = np.linalg.svd(np.sum(rotations, axis=0))
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    mean: FloatArray = u @ fix @ vt
    return mean


def _mean_transform(transforms: list[FloatArray]) -> FloatArray:
    return homogeneous(_mean_rotation([T[:3, :3] for T in transforms]), np.mean([T[:3, 3] for T in transforms], axis=0))
