"""Deprojection: librealsense's projection math, the foreground depth rule, pick points and obstacle clouds
against the simulated greenhouse's ground truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyrealsense2 as rs
import pytest
from scipy.spatial.transform import Rotation

from harvestd.config import Config
from harvestd.drivers.camera import CameraIntrinsics, RgbdFrame
from harvestd.vision.deproject import (
    base_from_camera,
    deproject_pixels,
    foreground_depth,
    obstacle_cloud,
    pick_point,
    project_points,
)
from sim_drivers.d415 import SimulatedD415, d415_intrinsics
from sim_drivers.greenhouse import generate_greenhouse, stem_axes

CONFIG = Config()
COEFFS = (-0.055, 0.065, -0.0005, 0.0006, -0.021)
RS_MODELS = {
    "none": rs.distortion.none,
    "brown_conrady": rs.distortion.brown_conrady,
    "inverse_brown_conrady": rs.distortion.inverse_brown_conrady,
    "modified_brown_conrady": rs.distortion.modified_brown_conrady,
}


def _rs_intrinsics(intr: CameraIntrinsics) -> rs.intrinsics:
    out = rs.intrinsics()
    out.width, out.height, out.fx, out.fy, out.ppx, out.ppy = (
        intr.width,
        intr.height,
        intr.fx,
        intr.fy,
        intr.ppx,
        intr.ppy,
    )
    out.model, out.coeffs = RS_MODELS[intr.model], list(intr.coeffs)
    return out


@pytest.mark.parametrize("model", list(RS_MODELS))
def test_projection_matches_pyrealsense2(model: str) -> None:
    intr = CameraIntrinsics(640, 480, 615.2, 614.8, 321.3, 238.9, model, COEFFS)  # type: ignore[arg-type]
    theirs = _rs_intrinsics(intr)
    rng = np.random.default_rng(1)
    points = np.column_stack((rng.uniform(-0.4, 0.4, 40), rng.uniform(-0.3, 0.3, 40), rng.uniform(0.3, 1.5, 40)))
    expected = np.array([rs.rs2_project_point_to_pixel(theirs, p.tolist()) for p in points])
    np.testing.assert_allclose(project_points(intr, points), expected, atol=2e-3)  # theirs is float32
    pixels = np.column_stack((rng.uniform(0, 639, 40), rng.uniform(0, 479, 40)))
    depth = rng.uniform(0.3, 2.0, 40)
    if model == "modified_brown_conrady":
        with pytest.raises(ValueError, match="forward-distorted"):
            deproject_pixels(intr, pixels, depth)
        return
    expected = np.array(
        [rs.rs2_deproject_pixel_to_point(theirs, p.tolist(), float(z)) for p, z in zip(pixels, depth, strict=True)]
    )
    np.testing.assert_allclose(deproject_pixels(intr, pixels, depth), expected, atol=1e-5)


def test_deproject_inverts_project_with_distortion() -> None:
    intr = d415_intrinsics()
    rng = np.random.default_rng(2)
    points = np.column_stack((rng.uniform(-0.3, 0.3, 50), rng.uniform(-0.2, 0.2, 50), rng.uniform(0.4, 2.0, 50)))
    np.testing.assert_allclose(deproject_pixels(intr, project_points(intr, points), points[:, 2]), points, atol=1e-7)


def test_base_from_camera_is_the_configured_pose() -> None:
    T = base_from_camera(CONFIG.camera)
    np.testing.assert_allclose(T[:3, 3], CONFIG.camera.base_from_camera_xyz)
    R = Rotation.from_quat(CONFIG.camera.base_from_camera_quat_xyzw).as_matrix()
    np.testing.assert_allclose(T[:3, :3], R)
    assert T[2, 0] == pytest.approx(0.0, abs=1e-3), "image x stays level"
    assert T[1, 2] < -0.8, "the default camera looks along -y, at the row"


def test_foreground_depth_keeps_the_thin_near_surface() -> None:
    window = np.full((5, 5), 2.0)  # background
    window[:, 2:4] = 0.60 + np.array([0.0, 0.001])  # a 2-pixel-wide peduncle, right of the centre column
    window[0, 0] = 0.0
    depth, count = foreground_depth(window, (2, 1))  # the pixel misses the peduncle by one
    assert depth == pytest.approx(0.6005, abs=1e-3) and count == 10
    stray = window.copy()
    stray[4, 0] = 0.3  # a lone flying pixel at the window's edge, nearer than everything
    assert foreground_depth(stray, (2, 1)) == pytest.approx((0.6005, 10), abs=1e-3)
    near_edge = window.copy()
    near_edge[:, 0] = 0.45  # a stem at the window's edge, not under the pixel
    near_edge[1:4, 1] = 2.0
    assert foreground_depth(near_edge, (2, 2))[0] == pytest.approx(0.6005, abs=1e-3)
    assert foreground_depth(np.zeros((5, 5)), (2, 2)) is None


@pytest.fixture(scope="module")
def scenes() -> list[tuple[SimulatedD415, RgbdFrame]]:
    out = []
    for seed in range(8):
        camera = SimulatedD415(generate_greenhouse(seed), CONFIG.camera, seed=seed)
        camera.connect()
        out.append((camera, camera.read_latest(max_age=10.0)))
    return out


def test_pick_points_within_a_few_millimetres_of_the_truth(scenes: list[tuple[SimulatedD415, RgbdFrame]]) -> None:
    errors = []
    for camera, frame in scenes:
        for label in camera.truth():
            if not label.pick_visible:
                continue
            result = pick_point(frame, label.pick_pixel, CONFIG.camera, CONFIG.environment)
            assert result.ok, result.reason
            errors.append(np.linalg.norm(result.point - np.array(label.pick_point)))
    errors = np.array(errors)
    assert len(errors) >= 30
    assert np.median(errors) < 0.002 and np.percentile(errors, 95) < 0.005 and errors.max() < 0.010


def test_pick_point_without_depth_says_why(scenes: list[tuple[SimulatedD415, RgbdFrame]]) -> None:
    camera, frame = scenes[0]
    blind = dataclasses.replace(frame, depth=np.zeros_like(frame.depth))
    result = pick_point(blind, (320.0, 240.0), CONFIG.camera, CONFIG.environment)
    assert not result.ok and result.point is None
    w = CONFIG.environment.depth_window_px
    assert result.reason == f"no valid depth in the {w}x{w} window at (320.0, 240.0)"
    outside = pick_point(frame, (700.0, 10.0), CONFIG.camera, CONFIG.environment)
    assert not outside.ok and "outside the image" in outside.reason
    camera.inject_zero_depth(1)
    zero = camera.read()
    assert not pick_point(zero, (100.0, 100.0), CONFIG.camera, CONFIG.environment).ok


def test_obstacle_cloud_is_the_stems_in_the_crop_box(scenes: list[tuple[SimulatedD415, RgbdFrame]]) -> None:
    camera, frame = scenes[1]
    greenhouse = camera.greenhouse
    truss = next(t for t in greenhouse.trusses if t.ripe)
    centre = np.array(truss.pick_point)
    env = CONFIG.environment
    cloud = obstacle_cloud(frame, centre, CONFIG.camera, env)
    half = np.array(env.crop_half_extent)
    assert len(cloud) > 500 and np.all(np.abs(cloud - centre) <= half + 1e-9)
    # Each point lies on some stem's surface, a fruit, a peduncle or a leaf: check the stems' share.
    axes = stem_axes(greenhouse.stems, cloud[:, 2])
    offset = np.hypot(axes[..., 0] - cloud[:, 0], axes[..., 1] - cloud[:, 1])
    radii = np.array([s.radius for s in greenhouse.stems])[:, None]
    on_stem = (np.abs(offset - radii) < 0.006).any(axis=0)
    assert on_stem.mean() > 0.3
    # Every `cloud_stride_px`-th pixel: a stride of 1 gives about four times the points.
    dense = obstacle_cloud(frame, centre, CONFIG.camera, dataclasses.replace(env, cloud_stride_px=1))
    assert 3.0 < len(dense) / len(cloud) < 5.0
    # Without the target truss: nothing is left inside its envelope, and the stems stay.
    tool = CONFIG.tool
    trimmed = obstacle_cloud(frame, centre, CONFIG.camera, env, exclude_truss=tool)
    rel = trimmed - centre
    inside = (
        (np.hypot(rel[:, 0], rel[:, 1]) < tool.truss_radius) & (rel[:, 2] < 0.01) & (rel[:, 2] > -tool.truss_bottom)
    )
    assert not inside.any() and len(trimmed) < len(cloud)
    fruits, _ = truss.fruit_array()
    near_fruit = np.linalg.norm(cloud[:, None] - fruits[None], axis=2).min(axis=1) < 0.035
    assert near_fruit.sum() > 20 and len(cloud) - len(trimmed) >= 0.9 * near_fruit.sum()
