"""The bench's scene families: each is what it says, deterministic, and readable as a scene file."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harvestd.benchmarking.truth import proofs, search
from harvestd.benchmarking.truth.arm import TruthArm
from harvestd.benchmarking.truth.world import ToolShape, TruthWorld
from harvestd.config import Config
from harvestd.plan_file import parse_scene
from harvestd.vision.point_cloud import CropBox
from sim_drivers.scene_families import FAMILIES, SceneFamily, bench_scene

CONFIG = Config()
ARM = TruthArm.from_config(CONFIG)
TOOL = ToolShape.from_config(CONFIG.tool)
SEEDS = range(2 * len(FAMILIES))


@pytest.fixture(scope="module")
def scenes():
    return [bench_scene(seed, CONFIG) for seed in SEEDS]


def proof(scene) -> str | None:
    return proofs.out_of_reach(ARM, scene.pick_point) or proofs.caged(
        scene.stems, scene.pick_point, TOOL, ARM, scene.ground_z, search.CLEAR_RADIUS, search.CLEAR_HEIGHTS
    )


def test_every_family_comes_in_turn_and_the_same_seed_gives_the_same_scene(scenes):
    assert [s.family for s in scenes] == [FAMILIES[seed % len(FAMILIES)] for seed in SEEDS]
    again = bench_scene(5, CONFIG)
    assert np.array_equal(again.cloud, scenes[5].cloud) and again.stems == scenes[5].stems


def test_the_truss_hangs_clear_and_the_start_is_clear_of_every_stem(scenes):
    for scene in scenes:
        world = TruthWorld(ARM, TOOL, scene.stems, scene.ground_z)
        assert world.clearance(scene.q_init, False)[0] > 0.0, scene.seed
        z = np.arange(scene.pick_point[2] - TOOL.truss_bottom, scene.pick_point[2] - TOOL.truss_top, 0.005)
        for stem in scene.stems:
            x = np.polynomial.polynomial.polyval(z, stem.coef_x)
            y = np.polynomial.polynomial.polyval(z, stem.coef_y)
            gap = np.hypot(x - scene.pick_point[0], y - scene.pick_point[1]) - stem.radius - TOOL.truss_radius
            assert gap.min() > 0.0, (scene.seed, scene.family)


def test_the_families_built_to_admit_no_pick_are_proven_so_and_no_other_is(scenes):
    for scene in scenes:
        if scene.family.built_infeasible:
            assert proof(scene) is not None, (scene.seed, scene.family)
        elif scene.family is not SceneFamily.GREENHOUSE and scene.family is not SceneFamily.OTHER_START:
            assert proof(scene) is None, (scene.seed, scene.family)


def test_an_edge_of_reach_truss_lies_beyond_the_greenhouse_band_and_out_of_reach_beyond_the_bound(scenes):
    for scene in scenes:
        distance = math.hypot(*scene.pick_point[:2])
        if scene.family is SceneFamily.EDGE_OF_REACH:
            assert 0.7 < distance < 0.9
        if scene.family is SceneFamily.OUT_OF_REACH:
            assert proofs.out_of_reach(ARM, scene.pick_point) is not None


def test_other_starts_are_not_home_and_lie_where_the_camera_sees(scenes):
    home = np.radians(CONFIG.arm.home_deg)
    for scene in scenes:
        if scene.family is not SceneFamily.OTHER_START:
            assert np.allclose(scene.q_init, home)
            continue
        assert not np.allclose(scene.q_init, home)
        world = TruthWorld(ARM, TOOL, scene.stems, scene.ground_z)
        a, b, radii = world.capsules(ARM.frames(scene.q_init), False)
        box = CropBox.around(scene.pick_point, CONFIG.environment)
        front = np.minimum(a[0, :, 1], b[0, :, 1]) - radii >= CONFIG.planner.row_front_y
        inside = box.contains(a[0]) & box.contains(b[0])
        assert np.all(front | inside)


def test_a_scene_is_a_scene_file_with_its_family(scenes):
    data = scenes[3].to_scene_json()
    assert data["family"] == scenes[3].family.value
    parsed = parse_scene(__import__("json").dumps(data))
    np.testing.assert_allclose(parsed.pick_point, scenes[3].pick_point)
    assert len(parsed.cloud) == len(scenes[3].cloud) > 1000
    assert np.all(CropBox.around(scenes[3].pick_point, CONFIG.environment).contains(scenes[3].cloud))
