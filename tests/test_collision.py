"""Collision geometry: closest points, capsule-to-stem distances against dense brute force, robot capsules."""

from __future__ import annotations

import numpy as np
import pytest
from stem_scenes import stem

from harvestd.config import Config
from harvestd.control.collision import (
    RobotCapsules,
    StemObstacles,
    clearance,
    closest_points_segments,
)
from harvestd.control.kinematics import ArmKinematics

CONFIG = Config()


def brute_segment_to_points(a: np.ndarray, b: np.ndarray, points: np.ndarray) -> float:
    d = b - a
    t = np.clip((points - a) @ d / max(float(d @ d), 1e-300), 0.0, 1.0)
    return float(np.min(np.linalg.norm(points - (a + t[:, None] * d), axis=1)))


def test_closest_points_of_segments_match_dense_sampling():
    rng = np.random.default_rng(0)
    s = np.linspace(0.0, 1.0, 801)
    for trial in range(60):
        p1, q1, p2, q2 = rng.normal(0.0, 1.0, (4, 3))
        if trial % 5 == 0:
            q1 = p1.copy()  # a point
        if trial % 7 == 0:
            q2 = p2 + 0.5 * (q1 - p1)  # parallel
        dist, on1, on2 = closest_points_segments(p1, q1, p2, q2)
        grid1 = p1 + s[:, None] * (q1 - p1)
        grid2 = p2 + s[:, None] * (q2 - p2)
        brute = np.min(np.linalg.norm(grid1[:, None] - grid2[None], axis=2))
        assert dist <= brute + 1e-12
        assert dist == pytest.approx(brute, abs=3e-3)
        assert np.linalg.norm(on1 - on2) == pytest.approx(dist)


STEMS = [
    stem(-0.1, -0.45, lean=(0.2, 0.1), bend=(0.4, -0.3), z_range=(0.2, 0.8), radius=0.006),
    stem(0.05, -0.5, lean=(-0.1, 0.0), bend=(-0.5, 0.2), z_range=(0.3, 0.9)),
    stem(0.2, -0.42, lean=(0.0, 0.3), z_range=(0.1, 0.7), radius=0.004),
]


def test_segment_to_stem_distances_match_brute_force_on_the_curve_and_its_extensions():
    rng = np.random.default_rng(1)
    obstacles = StemObstacles(STEMS)
    a = rng.uniform([-0.3, -0.7, -0.4], [0.4, -0.2, 1.5], (400, 3))  # also below and above the fitted ranges
    b = a + rng.normal(0.0, 0.12, (400, 3))
    b[::9] = a[::9]  # points
    result = obstacles.segment_distances(a, b)
    z = np.linspace(-2.0, 3.0, 125001)  # 40 um along the curve
    for k, s in enumerate(STEMS):
        curve = s.centre(z)
        for m in range(0, 400, 11):
            brute = brute_segment_to_points(a[m], b[m], curve)
            assert result.distance[m, k] == pytest.approx(brute, abs=1e-5)
            # the reported points are on the segment and on the axis, that distance apart
            assert np.linalg.norm(result.segment_point[m, k] - result.stem_point[m, k]) == pytest.approx(
                result.distance[m, k], abs=1e-9
            )
            on_axis = s.centre(result.stem_point[m, k, 2])
            assert np.linalg.norm(on_axis - result.stem_point[m, k]) < 1e-5


def test_capsule_clearance_is_signed_and_takes_the_nearest_stem():
    obstacles = StemObstacles([stem(0.0, -0.5), stem(0.3, -0.5, radius=0.004)])
    horizontal = np.array([[0.05, -0.5, 0.5], [0.2, -0.5, 0.5]])  # between the stems, along x
    c = obstacles.capsule_clearance(horizontal[0], horizontal[1], 0.02)
    assert c == pytest.approx(min(0.05 - 0.008, 0.1 - 0.004) - 0.02)
    overlapping = obstacles.capsule_clearance(np.array([0.0, -0.45, 0.5]), np.array([0.0, -0.6, 0.5]), 0.01)
    assert overlapping == pytest.approx(-0.018)
    assert StemObstacles([]).capsule_clearance(horizontal[0], horizontal[1], 0.02) == np.inf


def test_nearest_stem_point_and_tangent():
    obstacles = StemObstacles(STEMS)
    probe = STEMS[1].centre(0.55) + np.array([0.03, 0.0, 0.0])
    nearest = obstacles.nearest_stem_point(probe)
    assert nearest is not None and nearest.stem == 1
    assert nearest.clearance == pytest.approx(nearest.axis_distance - STEMS[1].radius)
    assert np.linalg.norm(nearest.point - probe) == pytest.approx(nearest.axis_distance)
    assert nearest.axis_distance <= 0.03 + 1e-9
    assert np.allclose(nearest.tangent, STEMS[1].tangent(nearest.point[2]), atol=0.01)  # a 5 mm chord
    assert abs(STEMS[1].tangent(nearest.point[2]) @ (probe - nearest.point)) < 1e-4  # the foot of the normal
    assert StemObstacles([]).nearest_stem_point(probe) is None


def test_robot_capsules_follow_the_frames():
    kin = ArmKinematics.from_config(CONFIG)
    capsules = RobotCapsules.from_tool_config(CONFIG.tool)
    q = np.radians([10.0, -20.0, -100.0, 10.0, -80.0, 30.0])
    frames = kin.frame_poses(q)
    a, b = capsules.segments(frames, holding_truss=True)
    assert a.shape == b.shape == (5, 3)
    assert np.allclose(b[0], kin.fk(q)[:3, 3])  # gripper: flange to TCP
    assert np.allclose(a[0], kin.fk_flange(q)[:3, 3])
    lengths = np.linalg.norm(b - a, axis=1)
    tool = CONFIG.tool
    assert lengths == pytest.approx([tool.length, 0.094, 0.1025, 0.2565, tool.truss_bottom - tool.truss_top])
    assert np.allclose(a[4], b[0] - [0.0, 0.0, tool.truss_top]) and np.allclose(b[4, :2], b[0, :2])
    assert capsules.radii(True).tolist() == [tool.radius, *[tool.link_radius] * 3, tool.truss_radius]
    assert capsules.segments(frames, holding_truss=False)[0].shape == (4, 3)


def test_clearance_of_configurations_is_the_minimum_over_capsules_and_is_vectorised():
    kin = ArmKinematics.from_config(CONFIG)
    capsules = RobotCapsules.from_tool_config(CONFIG.tool)
    rng = np.random.default_rng(2)
    q = np.radians(CONFIG.arm.home_deg) + rng.normal(0.0, 0.4, (12, 6))
    tcp = np.array([kin.fk(qi)[:3, 3] for qi in q])
    obstacles = StemObstacles([stem(float(tcp[0, 0]) + 0.05, float(tcp[0, 1]), radius=0.008)])
    held = np.arange(12) % 2 == 0
    batch = clearance(kin, q, obstacles, capsules, held)
    assert batch.shape == (12,)
    curve = obstacles.stems[0].centre(np.linspace(-1.0, 2.0, 60001))
    for i in range(12):
        a, b = capsules.segments(kin.frame_poses(q[i]), bool(held[i]))
        radii = capsules.radii(bool(held[i]))
        brute = min(brute_segment_to_points(a[m], b[m], curve) - r for m, r in enumerate(radii)) - 0.008
        assert batch[i] == pytest.approx(brute, abs=1e-4)
    assert batch[0] < 0.0  # the gripper tip is 5 cm from the stem axis: inside the gripper capsule + stem


def test_the_point_query_matches_the_segment_query():
    obstacles = StemObstacles(STEMS)
    rng = np.random.default_rng(5)
    for p in rng.uniform([-0.4, -0.8, -0.6], [0.4, -0.2, 1.6], (200, 3)):
        fast = obstacles.nearest_stem_point(p)
        general = obstacles.nearest_of(obstacles.segment_distances(p, p))
        assert fast.stem == general.stem
        assert fast.axis_distance == pytest.approx(general.axis_distance, abs=1e-12)
        assert np.allclose(fast.point, general.point) and np.allclose(fast.tangent, general.tangent)


def test_the_cheap_bound_never_overstates_and_exact_below_is_exact_where_it_matters():
    rng = np.random.default_rng(2)
    obstacles = StemObstacles(STEMS)
    a = rng.uniform([-0.3, -0.7, 0.0], [0.4, -0.2, 1.0], (3000, 3))
    b = a + rng.normal(0.0, 0.1, (3000, 3))
    exact = obstacles.capsule_clearance(a, b, 0.03)
    bound = obstacles.capsule_clearance_bound(a, b, 0.03)
    assert np.all(bound <= exact + 1e-12)
    assert np.max(exact - bound) < 0.05  # a bound, yet a useful one for these bent stems
    mixed = obstacles.capsule_clearance(a, b, 0.03, exact_below=0.02)
    near = exact < 0.02
    assert near.any() and (~near).any()
    assert np.array_equal(mixed[near], exact[near])
    assert np.all((mixed[~near] >= 0.02) & (mixed[~near] <= exact[~near] + 1e-12))
    assert np.all(StemObstacles([]).capsule_clearance(a, b, 0.03, exact_below=0.02) == np.inf)
