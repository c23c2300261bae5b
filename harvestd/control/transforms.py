"""Rigid-transform helpers shared by kinematics, planner and drivers.

Poses are 4x4 homogeneous matrices in the base frame. The controller's pose vector is
`[x, y, z, rx, ry, rz]` with ZYX Euler angles, `R = Rz(rz) @ Ry(ry) @ Rx(rx)` (what `getTcpPose`
reports). A pick pose has a horizontal approach axis `a(theta) = (sin theta, -cos theta, 0)` as tool z
and tool y pointing down, so the blades close in the horizontal plane.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def rot_x(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def homogeneous(rotation: ArrayLike, translation: ArrayLike) -> FloatArray:
    """The 4x4 matrix of a rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def invert(T: ArrayLike) -> FloatArray:
    """Inverse of a rigid transform (transpose of the rotation, no general matrix inverse)."""
    T = np.asarray(T, dtype=float)
    R = T[:3, :3]
    return homogeneous(R.T, -R.T @ T[:3, 3])


def pose_to_matrix(pose: ArrayLike) -> FloatArray:
    """`[x, y, z, rx, ry, rz]` (ZYX Euler, `R = Rz(rz) Ry(ry) Rx(rx)`) to a 4x4 matrix."""
    x, y, z, rx, ry, rz = _six(pose, "pose")
    return homogeneous(rot_z(rz) @ rot_y(ry) @ rot_x(rx), (x, y, z))


def matrix_to_pose(T: ArrayLike) -> FloatArray:
    """A 4x4 matrix to `[x, y, z, rx, ry, rz]` (ZYX Euler), the inverse of `pose_to_matrix`.

    `ry` is in [-pi/2, pi/2]. At gimbal lock (`|ry| = pi/2`) only `rz - rx` (or `rz + rx`) is
    defined; `rx = 0` is reported then, as controllers do.
    """
    T = np.asarray(T, dtype=float)
    R = T[:3, :3]
    cos_ry = math.hypot(R[0, 0], R[1, 0])
    ry = math.atan2(-R[2, 0], cos_ry)
    if cos_ry > 1e-12:
        rx = math.atan2(R[2, 1], R[2, 2])
        rz = math.atan2(R[1, 0], R[0, 0])
    else:
        rx = 0.0
        rz = math.atan2(-R[0, 1], R[1, 1])
    return np.array([T[0, 3], T[1, 3], T[2, 3], rx, ry, rz])


def orientation_error(R_target: ArrayLike, R: ArrayLike) -> FloatArray:
    """Rotation vector (base frame) that turns `R` into `R_target`: `log(R_target R^T)`.

    Its norm is the angle between the two orientations; to first order it equals the angular
    velocity times time, so it pairs with the angular rows of a base-frame Jacobian.
    """
    return np.asarray(pin.log3(np.asarray(R_target, dtype=float) @ np.asarray(R, dtype=float).T))


def approach_axis(theta: float) -> FloatArray:
    """The horizontal approach direction at yaw `theta` from the base's -y axis (counter-clockwise)."""
    return np.array([math.sin(theta), -math.cos(theta), 0.0])


def approach_pose(point: ArrayLike, theta: float, y_up: bool = False) -> FloatArray:
    """The pick pose at `point`: tool z = `a(theta)`, tool y straight down (or up: the gripper is symmetric
    about its blades' plane), tool x = y × z."""
    return approach_poses(_three(point, "point"), theta, y_up)


def approach_poses(points: ArrayLike, theta: ArrayLike, y_up: ArrayLike = False) -> FloatArray:
    """`approach_pose` for points (..., 3), yaws (...) and ways up (...) broadcast together: (..., 4, 4)."""
    p = np.asarray(points, dtype=float)
    t = np.asarray(theta, dtype=float)
    shape = np.broadcast_shapes(p.shape[:-1], t.shape, np.shape(y_up))
    p = np.broadcast_to(p, (*shape, 3))
    t = np.broadcast_to(t, shape)
    sign = np.where(np.broadcast_to(np.asarray(y_up, dtype=bool), shape), 1.0, -1.0)  # tool y's z component
    s, c = np.sin(t), np.cos(t)
    T = np.zeros((*shape, 4, 4))
    T[..., 0, 0], T[..., 1, 0] = c * sign, s * sign  # x = y × z
    T[..., 2, 1] = sign
    T[..., 0, 2], T[..., 1, 2] = s, -c  # z: the approach axis
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def _six(values: ArrayLike, what: str) -> FloatArray:
    array = np.asarray(values, dtype=float)
    if array.shape != (6,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{what} must be 6 finite numbers, got {np.asarray(values).tolist()}")
    return array


def _three(values: ArrayLike, what: str) -> FloatArray:
    array = np.asarray(values, dtype=float)
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{what} must be 3 finite numbers, got {np.asarray(values).tolist()}")
    return array


def as_point(v: ArrayLike) -> tuple[float, float, float]:
    """A point (3,) as a tuple of floats (for frozen dataclasses and cache keys)."""
    a = np.asarray(v, dtype=float)
    return (float(a[0]), float(a[1]), float(a[2]))
