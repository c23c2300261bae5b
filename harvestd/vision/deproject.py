"""Pixels and aligned depth to base-frame points: the pick point `P_d` and the obstacle cloud around it.

Projection follows librealsense (`rs2_project_point_to_pixel`, `rs2_deproject_pixel_to_point`): pixel
(0, 0) is the centre of the top-left pixel, the optical frame has x right, y down, z forward, and the
distortion models and coefficient order (k1, k2, p1, p2, k3) are theirs. The functions here are
vectorised numpy versions of those two, checked against pyrealsense2 in the tests.

The pick point's depth is the median over a small window of the valid depths **of the nearest
surface** in it: the peduncle is a few pixels wide, and background pixels in the window (a stem or
the next row behind it) must not drag the median.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from harvestd.config import CameraConfig, EnvironmentConfig, ToolConfig
from harvestd.drivers.camera import CameraIntrinsics, RgbdFrame
from harvestd.vision.point_cloud import CropBox

FloatArray = NDArray[np.float64]

_UNDISTORT_ITERATIONS = 10  # as librealsense
SURFACE_GAP = 0.015  # m: depths further apart than this (plus noise) in the window are different surfaces
SURFACE_GAP_PER_M2 = 0.01  # the gap grows with range squared, like the stereo noise
MIN_SURFACE_PIXELS = 3
MIN_CORE_PIXELS = 2
PEDUNCLE_RADIUS = 0.003  # m: a truss peduncle is 5-8 mm thick; the cut is on its axis


def base_from_camera(camera: CameraConfig) -> FloatArray:
    """The 4x4 pose of the camera's optical frame in the arm's base frame (the hand-eye calibration)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(camera.base_from_camera_quat_xyzw).as_matrix()
    T[:3, 3] = camera.base_from_camera_xyz
    return T


def project_points(intrinsics: CameraIntrinsics, points: ArrayLike) -> FloatArray:
    """(n, 2) pixels of (n, 3) points in the optical frame (`rs2_project_point_to_pixel`)."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    k1, k2, p1, p2, k3 = intrinsics.coeffs
    if intrinsics.model in ("modified_brown_conrady", "inverse_brown_conrady"):
        r2 = x * x + y * y
        f = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        x, y = x * f, y * f
        x, y = x + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x), y + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y)
    elif intrinsics.model == "brown_conrady":
        r2 = x * x + y * y
        f = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        x, y = x * f + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x), y * f + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y)
    return np.column_stack((x * intrinsics.fx + intrinsics.ppx, y * intrinsics.fy + intrinsics.ppy))


def undistort(intrinsics: CameraIntrinsics, pixels: ArrayLike) -> FloatArray:
    """(n, 2) normalised image coordinates (x/z, y/z) of (n, 2) pixels: the rays of `deproject_pixels`."""
    uv = np.asarray(pixels, dtype=float).reshape(-1, 2)
    x0 = (uv[:, 0] - intrinsics.ppx) / intrinsics.fx
    y0 = (uv[:, 1] - intrinsics.ppy) / intrinsics.fy
    k1, k2, p1, p2, k3 = intrinsics.coeffs
    x, y = x0.copy(), y0.copy()
    if intrinsics.model == "modified_brown_conrady":
        raise ValueError("cannot deproject from a forward-distorted (modified Brown-Conrady) image")
    if intrinsics.model in ("inverse_brown_conrady", "brown_conrady"):
        inverse = intrinsics.model == "inverse_brown_conrady"
        for _ in range(_UNDISTORT_ITERATIONS):
            r2 = x * x + y * y
            icdist = 1.0 / (1.0 + ((k3 * r2 + k2) * r2 + k1) * r2)
            xq, yq = (x / icdist, y / icdist) if inverse else (x, y)
            dx = 2.0 * p1 * xq * yq + p2 * (r2 + 2.0 * xq * xq)
            dy = 2.0 * p2 * xq * yq + p1 * (r2 + 2.0 * yq * yq)
            x, y = (x0 - dx) * icdist, (y0 - dy) * icdist
    return np.column_stack((x, y))


def deproject_pixels(intrinsics: CameraIntrinsics, pixels: ArrayLike, depth: ArrayLike) -> FloatArray:
    """(n, 3) optical-frame points of (n, 2) pixels at depths (n,) in metres (`rs2_deproject_pixel_to_point`)."""
    xy = undistort(intrinsics, pixels)
    z = np.asarray(depth, dtype=float).reshape(-1)
    return np.column_stack((xy * z[:, None], z))


@functools.lru_cache(maxsize=8)
def pixel_rays(intrinsics: CameraIntrinsics) -> FloatArray:
    """(H, W, 2) normalised coordinates of every pixel centre (read-only, cached per intrinsics)."""
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
    rays = undistort(intrinsics, np.column_stack((u.ravel(), v.ravel()))).reshape(
        intrinsics.height, intrinsics.width, 2
    )
    rays.flags.writeable = False
    return rays


@dataclass(frozen=True, eq=False)
class PickPointResult:
    """The pick point of one pixel, or why there is none (`point` is None then)."""

    pixel: tuple[float, float]
    point: FloatArray | None  # base frame
    point_camera: FloatArray | None  # optical frame
    depth: float | None  # metres along the optical axis, of the point (the surface median moved to the axis)
    surface_pixels: int  # window pixels on the foreground surface
    valid_pixels: int  # window pixels with any depth
    reason: str | None

    @property
    def ok(self) -> bool:
        return self.point is not None


def foreground_depth(window: ArrayLike, centre: tuple[int, int]) -> tuple[float, int] | None:
    """Median depth of the surface under the window's centre, and how many window pixels it has.

    `window` holds depths in metres (0 = none); `centre` is the (row, col) of the pixel of interest in
    it. The sorted valid depths split into surfaces where consecutive values jump by more than noise
    allows. The surface is the nearest one with at least `MIN_CORE_PIXELS` pixels in the 3x3 core
    around the centre: a thin peduncle is in the core even when the pixel misses it by one, while the
    background behind it, or a stem or stray pixel at the window's edge, does not decide. Without
    such a surface, the nearest with `MIN_SURFACE_PIXELS` in the window, else the largest. None when
    the window has no depth at all.
    """
    depth = np.asarray(window, dtype=float)
    rows, cols = np.nonzero(depth > 0)
    if not len(rows):
        return None
    values = depth[rows, cols]
    order = np.argsort(values, kind="stable")
    d = values[order]
    gap = SURFACE_GAP + SURFACE_GAP_PER_M2 * d[:-1] ** 2
    surface_of = np.empty(len(d), dtype=np.int64)
    surface_of[order] = np.concatenate(([0], np.cumsum(np.diff(d) > gap)))
    core = (np.abs(rows - centre[0]) <= 1) & (np.abs(cols - centre[1]) <= 1)
    in_core = np.bincount(surface_of[core], minlength=surface_of.max() + 1)
    sizes = np.bincount(surface_of)
    candidates = np.flatnonzero(in_core >= MIN_CORE_PIXELS)  # surfaces are numbered nearest first
    if not len(candidates):
        candidates = np.flatnonzero(sizes >= min(MIN_SURFACE_PIXELS, len(d)))
    chosen = int(candidates[0]) if len(candidates) else int(np.argmax(sizes))
    surface = values[surface_of == chosen]
    return float(np.median(surface)), len(surface)


def pick_point(
    frame: RgbdFrame,
    pixel: tuple[float, float],
    camera: CameraConfig,
    environment: EnvironmentConfig,
    surface_offset: float = PEDUNCLE_RADIUS,
) -> PickPointResult:
    """The base-frame point under `pixel` (sub-pixel, colour image) with the window's foreground depth.

    The camera sees the peduncle's near surface; the cutting point is on its axis, `surface_offset`
    further along the ray.
    """
    u, v = float(pixel[0]), float(pixel[1])
    intr = frame.intrinsics
    inside = -0.5 <= u < intr.width - 0.5 and -0.5 <= v < intr.height - 0.5
    if not (math.isfinite(u) and math.isfinite(v)) or not inside:
        return PickPointResult((u, v), None, None, None, 0, 0, f"pixel ({u:.1f}, {v:.1f}) is outside the image")
    half = environment.depth_window_px // 2
    col, row = round(u), round(v)
    top, left = max(row - half, 0), max(col - half, 0)
    window = frame.depth[top : row + half + 1, left : col + half + 1].astype(float) * frame.depth_scale
    valid = int(np.count_nonzero(window))
    found = foreground_depth(window, (row - top, col - left))
    if found is None:
        size = environment.depth_window_px
        return PickPointResult(
            (u, v), None, None, None, 0, 0, f"no valid depth in the {size}x{size} window at ({u:.1f}, {v:.1f})"
        )
    depth, surface = found
    point_camera = deproject_pixels(intr, [(u, v)], [depth])[0]
    point_camera *= 1.0 + surface_offset / np.linalg.norm(point_camera)
    T = base_from_camera(camera)
    point = T[:3, :3] @ point_camera + T[:3, 3]
    return PickPointResult((u, v), point, point_camera, float(point_camera[2]), surface, valid, None)


def obstacle_cloud(
    frame: RgbdFrame,
    pick_point: ArrayLike,
    camera: CameraConfig,
    environment: EnvironmentConfig,
    exclude_truss: ToolConfig | None = None,
) -> FloatArray:
    """(n, 3) base-frame points of every `cloud_stride_px`-th depth pixel inside the crop box around `P_d`.

    With `exclude_truss`, points inside the held-truss envelope under the pick point (the tool's
    `truss_radius` around the vertical through `P_d`, from just above it to `truss_bottom` below) are
    dropped: they are the target truss's fruits, not obstacles, and no stem can pass through there
    without the truss touching it.
    """
    stride = environment.cloud_stride_px
    rays = pixel_rays(frame.intrinsics)[::stride, ::stride].reshape(-1, 2)
    depth = frame.depth[::stride, ::stride].reshape(-1)
    valid = depth > 0
    z = depth[valid].astype(float) * frame.depth_scale
    points_camera = np.column_stack((rays[valid] * z[:, None], z))
    T = base_from_camera(camera)
    points = points_camera @ T[:3, :3].T + T[:3, 3]
    centre = np.asarray(pick_point, dtype=float).reshape(3)
    keep = CropBox.around(centre, environment).contains(points)
    if exclude_truss is not None:
        offset = points - centre
        inside = (
            (np.hypot(offset[:, 0], offset[:, 1]) < exclude_truss.truss_radius)
            & (offset[:, 2] < 0.01)
            & (offset[:, 2] > -exclude_truss.truss_bottom)
        )
        keep &= ~inside
    return points[keep]
