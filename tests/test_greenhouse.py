"""The simulated greenhouse: determinism, the invariants its users rely on, and the pick scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harvestd.benchmarking.truth.arm import TruthArm
from harvestd.benchmarking.truth.proofs import out_of_reach
from harvestd.config import Config
from harvestd.vision.point_cloud import CropBox
from harvestd.vision.stems import StemCurve
from sim_drivers.greenhouse import (
    GROUND_Z,
    NEAR_STEM,
    PICK_BEARING,
    PICK_DISTANCE,
    RIPE_HEIGHT,
    UNRIPE_HEIGHT,
    Greenhouse,
    generate_greenhouse,
    pick_scene,
    sample_stem_cloud,
    stem_axes,
)
from sim_drivers.stem_cloud import RANGE_NOISE

SEEDS = range(10)
CONFIG = Config()


@pytest.fixture(scope="module")
def greenhouses() -> list[Greenhouse]:
    return [generate_greenhouse(seed) for seed in SEEDS]


def _axis_samples(stem: StemCurve, z_lo: float, z_hi: float, step: float = 0.002) -> np.ndarray:
    return stem.centre(np.arange(z_lo, z_hi + step, step))


def test_same_seed_same_greenhouse_and_seeds_differ() -> None:
    assert generate_greenhouse(7) == generate_greenhouse(7)
    assert generate_greenhouse(7).to_json() == generate_greenhouse(7).to_json()
    assert generate_greenhouse(7).stems != generate_greenhouse(8).stems


def test_stems_hang_from_the_wire_to_the_ground(greenhouses: list[Greenhouse]) -> None:
    for g in greenhouses:
        assert len(g.stems) >= 8
        for stem in g.stems:
            assert isinstance(stem, StemCurve)
            assert stem.z_range[0] == GROUND_Z and 1.6 <= stem.z_range[1] <= 2.0
            assert 0.004 <= stem.radius <= 0.008
            tangents = stem.tangent(np.linspace(-0.3, 1.0, 30))
            assert np.all(tangents[:, 2] > 0.85), "stems hang roughly vertically"


def test_stem_axes_match_stem_curve(greenhouses: list[Greenhouse]) -> None:
    z = np.linspace(-1.5, 2.5, 41)  # beyond both ends too, where the curve goes on along its tangent
    axes = stem_axes(greenhouses[0].stems, z)
    for stem, axis in zip(greenhouses[0].stems, axes, strict=True):
        np.testing.assert_allclose(axis, stem.centre(z), atol=1e-12)


def test_pick_points_lie_in_the_reachable_band_near_one_to_four_stems(greenhouses: list[Greenhouse]) -> None:
    for g in greenhouses:
        for truss in g.trusses:
            x, y, z = truss.pick_point
            assert PICK_DISTANCE[0] <= math.hypot(x, y) <= PICK_DISTANCE[1]
            assert abs(math.atan2(x, -y)) <= PICK_BEARING
            assert (
                (RIPE_HEIGHT if truss.ripe else UNRIPE_HEIGHT)[0]
                <= z
                <= (RIPE_HEIGHT if truss.ripe else UNRIPE_HEIGHT)[1]
            )
            near = [s for s in g.stems if math.hypot(*(s.centre(z)[:2] - (x, y))) < NEAR_STEM]
            assert 1 <= len(near) <= 4
            assert g.stems[truss.stem_index] in near


def test_trusses_clear_every_stem_by_five_millimetres(greenhouses: list[Greenhouse]) -> None:
    for g in greenhouses:
        for truss in g.trusses:
            centres, radii = truss.fruit_array()
            assert 4 <= len(radii) <= 10
            assert np.all((radii >= 0.015) & (radii <= 0.030))
            z_lo, z_hi = centres[:, 2].min() - 0.04, centres[:, 2].max() + 0.04
            for stem in g.stems:
                axis = _axis_samples(stem, z_lo, z_hi)
                gap = np.linalg.norm(centres[:, None] - axis[None], axis=2).min(axis=1) - radii - stem.radius
                assert gap.min() >= 0.005
            # The fruits hang under the pick point, inside the held-truss envelope of the planner.
            pick = np.array(truss.pick_point)
            assert np.all(np.hypot(*(centres[:, :2] - pick[:2]).T) + radii <= CONFIG.tool.truss_radius)
            assert np.all(centres[:, 2] + radii <= pick[2] - CONFIG.tool.truss_top + 1e-9)
            assert np.all(centres[:, 2] - radii >= pick[2] - CONFIG.tool.truss_bottom - 1e-9)
            assert truss.peduncle[2] == truss.pick_point


def test_every_greenhouse_mixes_ripe_and_unripe(greenhouses: list[Greenhouse]) -> None:
    for g in greenhouses:
        ripe = [t.ripe for t in g.trusses]
        assert len(ripe) == 6 and any(ripe) and not all(ripe)
        for truss in g.trusses:
            assert truss.ripe == (truss.ripeness >= 0.7)


def test_no_ripe_truss_lies_provably_out_of_reach(greenhouses: list[Greenhouse]) -> None:
    arm = TruthArm.from_config(CONFIG)
    ripe = [t for g in greenhouses for t in g.trusses if t.ripe]
    assert ripe and all(out_of_reach(arm, t.pick_point) is None for t in ripe)


def test_without_truss_keeps_indices_and_hides_it(greenhouses: list[Greenhouse]) -> None:
    g = greenhouses[0]
    picked = g.without_truss(2)
    assert [i for i, _ in picked.present()] == [0, 1, 3, 4, 5]
    assert picked.trusses == g.trusses and picked.picked == {2}
    with pytest.raises(IndexError, match="truss 9"):
        g.without_truss(9)


def test_stem_cloud_is_the_camera_facing_surface_with_noise_and_outliers(greenhouses: list[Greenhouse]) -> None:
    g = greenhouses[1]
    centre = np.array(g.trusses[0].pick_point)
    box = CropBox.around(centre, CONFIG.environment)
    camera = np.array(CONFIG.camera.base_from_camera_xyz)
    cloud = sample_stem_cloud(g.stems, box, camera, np.random.default_rng(0))
    assert cloud.shape[1] == 3 and len(cloud) > 1000
    assert np.all(box.contains(cloud))
    # Distance of each point to the nearest stem axis, and whether it lies on the camera's side.
    z = np.clip(cloud[:, 2], -0.8, 2.0)
    axes = stem_axes(g.stems, z)  # (S, n, 3)
    radial = cloud[None] - axes
    radial[..., 2] = 0.0
    distance = np.linalg.norm(radial, axis=2)
    nearest = np.argmin(distance, axis=0)
    columns = np.arange(len(cloud))
    radii = np.array([s.radius for s in g.stems])
    off_surface = np.abs(distance[nearest, columns] - radii[nearest])
    ranges = np.linalg.norm(cloud - camera, axis=1)
    on_stem = off_surface < 0.002 + 3.0 * RANGE_NOISE * ranges**2  # within 3 sigma of the range noise
    assert 0.95 <= on_stem.mean() < 0.995, "about 1-2 % outliers and flying points"
    to_camera = (camera - axes[nearest, columns])[:, :2]
    to_camera /= np.linalg.norm(to_camera, axis=1, keepdims=True)
    towards = np.sum(radial[nearest, columns][:, :2] * to_camera, axis=1)  # -r behind the axis .. +r in front
    assert (towards > -0.5 * radii[nearest])[on_stem].mean() > 0.99  # a whole tube would give 67 %


def test_pick_scene_is_a_ripe_truss_in_the_scene_file_format() -> None:
    scene = pick_scene(3)
    assert scene.truss.ripe
    data = scene.to_scene_json()
    assert set(data) == {"version", "robot", "q_init", "pick_point", "place_point", "cloud"}
    assert data["version"] == 1 and data["robot"] == "aubo_i3"
    np.testing.assert_allclose(data["q_init"], np.radians(CONFIG.arm.home_deg))
    assert data["place_point"] == list(CONFIG.planner.place_point)
    assert data["pick_point"] == list(scene.truss.pick_point)
    cloud = np.array(data["cloud"])
    assert cloud.shape == scene.cloud.shape and 1000 < len(cloud) < 40000
    assert pick_scene(3).to_scene_json() == data


def test_pick_scenes_vary_in_difficulty() -> None:
    scenes = [pick_scene(seed) for seed in range(12)]
    assert len({s.near_stems for s in scenes}) >= 3
    assert all(1 <= s.near_stems <= 4 for s in scenes)
