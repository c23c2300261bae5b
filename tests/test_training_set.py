"""The simulated training set: harder greenhouses and the share of them in a training set."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from harvestd.config import Config
from harvestd.vision.labelled import TrainingClasses
from sim_drivers.greenhouse import generate_greenhouse
from sim_drivers.harder_greenhouses import CAMERA_SHIFT_M, CAMERA_TURN_DEG, LEAF_HEIGHT, TRUSSES, harder_greenhouse
from sim_drivers.training_set import greenhouse_samples

CONFIG = Config()


def test_harder_greenhouses_add_leaves_at_fruit_height_crowd_trusses_and_move_the_camera() -> None:
    for seed in range(1000, 1006):
        harder, camera = harder_greenhouse(seed, CONFIG)
        assert TRUSSES[0] <= len(harder.trusses) <= TRUSSES[1]
        plain = generate_greenhouse(seed, len(harder.trusses), CONFIG)
        assert harder.trusses == plain.trusses
        extra = harder.leaves[len(plain.leaves) :]
        assert len(extra) >= 2 and all(LEAF_HEIGHT[0] <= leaf.midrib[0][2] <= LEAF_HEIGHT[1] for leaf in extra)
        assert harder.lighting != plain.lighting
        shift = np.subtract(camera.base_from_camera_xyz, CONFIG.camera.base_from_camera_xyz)
        assert np.all(np.abs(shift) <= CAMERA_SHIFT_M) and np.linalg.norm(shift) > 0
        turn = (
            Rotation.from_quat(camera.base_from_camera_quat_xyzw)
            * Rotation.from_quat(CONFIG.camera.base_from_camera_quat_xyzw).inv()
        )
        assert 0 < np.degrees(turn.magnitude()) <= np.sqrt(3) * CAMERA_TURN_DEG


def test_harder_share_picks_seeds_without_changing_the_plain_ones() -> None:
    classes = TrainingClasses.from_config(CONFIG)
    plain, none_harder = greenhouse_samples(1000, CONFIG, classes), greenhouse_samples(1000, CONFIG, classes, 0.0)
    all_harder = greenhouse_samples(1000, CONFIG, classes, 1.0)
    for a, b in zip(plain, none_harder, strict=True):
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.boxes, b.boxes)
    assert not np.array_equal(plain[0].image, all_harder[0].image)
