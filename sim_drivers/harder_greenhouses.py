"""Harder greenhouses for training the detector than the robot's simulator generates by default.

Leaves left at fruit height hide parts of trusses, up to ten trusses crowd a scene (neighbours overlap,
unripe beside ripe), the light ranges wider, and the camera is moved and turned a little so that trusses
fall at the frame's edges. The greenhouse's own seeded generation is unchanged; this varies its output.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from harvestd.config import CameraConfig, Config
from sim_drivers.greenhouse import Greenhouse, Lighting, Vec3, generate_greenhouse, leaf

TRUSSES = (6, 10)
EXTRA_LEAVES = (2, 6)
LEAF_HEIGHT = (0.0, 0.7)  # m: the pick band and just above it
CAMERA_SHIFT_M = (0.10, 0.05, 0.10)  # +- along base x, y, z
CAMERA_TURN_DEG = 10.0  # +- about each axis


def harder_greenhouse(seed: int, config: Config) -> tuple[Greenhouse, CameraConfig]:
    """Greenhouse `seed` made harder, and the camera that looks at it."""
    rng = np.random.default_rng([seed, 15])
    greenhouse = generate_greenhouse(seed, int(rng.integers(TRUSSES[0], TRUSSES[1] + 1)), config)
    stems = greenhouse.stems
    extra = []
    for _ in range(int(rng.integers(*EXTRA_LEAVES))):
        index = int(rng.integers(len(stems)))
        extra.append(leaf(rng, index, stems[index], float(rng.uniform(*LEAF_HEIGHT))))
    greenhouse = dataclasses.replace(greenhouse, leaves=greenhouse.leaves + tuple(extra), lighting=_lighting(rng))
    return greenhouse, _moved_camera(config.camera, rng)


def _lighting(rng: np.random.Generator) -> Lighting:
    direction = rng.normal(size=3)
    direction[2] = abs(direction[2]) + 0.2  # from above the horizon
    balance = 1.0 + rng.normal(0.0, 0.08, 3)
    return Lighting(
        direction=_vec3(direction / np.linalg.norm(direction)),
        ambient=float(rng.uniform(0.2, 0.7)),
        diffuse=float(rng.uniform(0.3, 0.9)),
        white_balance=_vec3(balance / balance.mean()),
    )


def _vec3(v: np.ndarray) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


def _moved_camera(camera: CameraConfig, rng: np.random.Generator) -> CameraConfig:
    shift = rng.uniform(-1.0, 1.0, 3) * CAMERA_SHIFT_M
    turn = Rotation.from_euler("xyz", rng.uniform(-CAMERA_TURN_DEG, CAMERA_TURN_DEG, 3), degrees=True)
    rotation = turn * Rotation.from_quat(camera.base_from_camera_quat_xyzw)
    return dataclasses.replace(
        camera,
        base_from_camera_xyz=tuple(float(v) for v in np.asarray(camera.base_from_camera_xyz) + shift),
        base_from_camera_quat_xyzw=tuple(float(v) for v in rotation.as_quat()),
    )
