"""The other trusses' fruits taken out of a target's obstacle cloud, on a rendered frame of the simulated D415.

Seed 1 has three ripe trusses next to others: with the raw clouds the environment model turns neighbouring
fruits into thick tubes, which OPS reads as stems through the target's own truss. The points taken out are
checked against the greenhouse's ground truth: they lie on the fruits and peduncles of trusses, none on a stem.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from harvestd.config import Config
from harvestd.drivers.camera import RgbdFrame
from harvestd.hanging_trusses import hanging_trusses, without_hanging_trusses
from harvestd.vision.detector import Detector
from harvestd.vision.environment import build_environment_model
from harvestd.vision.perception import PerceptionResult, perceive_frame
from sim_drivers.d415 import SimulatedD415
from sim_drivers.greenhouse import Greenhouse, generate_greenhouse, stem_points

CONFIG = Config()
SEED = 1
THICK_M = 0.012  # thicker than any stem of the greenhouse (4-8 mm)
ON_SURFACE_M = 0.006  # a point this near a surface lies on it (depth noise of the D415 at 0.6 m included)


@pytest.fixture(scope="module")
def greenhouse() -> Greenhouse:
    return generate_greenhouse(SEED, CONFIG.scene.trusses, CONFIG)


@pytest.fixture(scope="module")
def seen(greenhouse: Greenhouse) -> tuple[RgbdFrame, PerceptionResult]:
    camera = SimulatedD415(greenhouse, CONFIG.camera, SEED)
    camera.connect()
    try:
        frame = camera.read(5.0)
    finally:
        camera.disconnect()
    return frame, perceive_frame(frame, Detector.from_config(CONFIG.detector), CONFIG, with_stems=False)


def thick_tubes(cloud: np.ndarray, point: tuple[float, float, float]) -> int:
    viewpoint = CONFIG.camera.base_from_camera_xyz
    model = build_environment_model(cloud, point, CONFIG.environment, viewpoint)
    return sum(stem.radius > THICK_M for stem in model.stems)


def distance_to_stems(greenhouse: Greenhouse, points: np.ndarray) -> np.ndarray:
    axis = stem_points(greenhouse.stems, float(points[:, 2].min()) - 0.01, float(points[:, 2].max()) + 0.01, 0.002)
    near = np.full(len(points), np.inf)
    for x, y, z, radius in axis:
        level = np.abs(points[:, 2] - z) <= 0.001
        near[level] = np.minimum(near[level], np.hypot(points[level, 0] - x, points[level, 1] - y) - radius)
    return near


def distance_to_trusses(greenhouse: Greenhouse, points: np.ndarray) -> np.ndarray:
    near = np.full(len(points), np.inf)
    for truss in greenhouse.trusses:
        centres, radii = truss.fruit_array()
        fruit = np.linalg.norm(points[:, None] - centres[None], axis=2) - radii
        near = np.minimum(near, fruit.min(axis=1))
        polyline = np.array(truss.peduncle)
        for a, b in itertools.pairwise(polyline):
            t = np.clip((points - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
            along = np.linalg.norm(points - (a + t[:, None] * (b - a)), axis=1) - truss.peduncle_radius
            near = np.minimum(near, along)
    return near


def test_every_truss_in_view_is_found_with_its_pick_point(greenhouse, seen):
    frame, result = seen
    found = hanging_trusses(frame, result.detections, CONFIG)
    truth = greenhouse.pick_points
    errors = [float(np.min(np.linalg.norm(truth - truss.pick_point, axis=1))) for truss in found]
    assert len(found) >= len(result.targets) + 2  # the ripe targets and unripe neighbours
    assert max(errors) < 0.01, errors


def test_neighbouring_fruits_leave_the_cloud_and_no_stem_point_does(greenhouse, seen):
    frame, result = seen
    found = hanging_trusses(frame, result.detections, CONFIG)
    tubes_before = tubes_after = 0
    for target in result.targets:
        cleaned = without_hanging_trusses(target.cloud, found, frame.intrinsics, CONFIG)
        kept = {tuple(p) for p in cleaned.tolist()}
        removed = np.array([p for p in target.cloud.tolist() if tuple(p) not in kept]).reshape(-1, 3)
        if len(removed):  # a few are the camera's mixed pixels at fruit edges, in the air between surfaces
            assert np.mean(distance_to_trusses(greenhouse, removed) < ON_SURFACE_M) > 0.98
            assert np.all(distance_to_stems(greenhouse, removed) > ON_SURFACE_M)
        tubes_before += thick_tubes(target.cloud, target.point)
        tubes_after += thick_tubes(cleaned, target.point)
    assert tubes_before >= 3  # the scene shows what the filter is for
    assert tubes_after == 0


def test_nothing_seen_leaves_the_cloud_as_it_is(seen):
    frame, result = seen
    cloud = result.targets[0].cloud
    assert without_hanging_trusses(cloud, [], frame.intrinsics, CONFIG) is cloud
