"""Hand-made stem scenes for the planning tests: stems as StemCurves, clouds sampled from their surfaces.

A stem is a quartic space curve (here at most quadratic: a lean and a bend) over the greenhouse's full
height; the camera sees the half of each stem's surface that faces it, evenly across its silhouette
(as depth pixels fall), with noise and a few stray points.
"""

from __future__ import annotations

import numpy as np

from harvestd.config import Config
from harvestd.vision.stems import StemCurve

CAMERA = np.array(Config().camera.base_from_camera_xyz)


def stem(
    x: float,
    y: float,
    z: float = 0.5,
    lean: tuple[float, float] = (0.0, 0.0),
    bend: tuple[float, float] = (0.0, 0.0),
    radius: float = 0.008,
    z_range: tuple[float, float] = (-0.6, 2.0),
) -> StemCurve:
    """A stem through (x, y) at height z, leaning `lean` (dx/dz, dy/dz) there and curving `bend` (d2x/dz2 / 2)."""
    (lx, ly), (bx, by) = lean, bend

    def coefficients(c: float, slope: float, curve: float) -> tuple[float, float, float, float, float]:
        # c + slope (s - z) + curve (s - z)^2 expanded in s
        return (c - slope * z + curve * z * z, slope - 2 * curve * z, curve, 0.0, 0.0)

    return StemCurve(coefficients(x, lx, bx), coefficients(y, ly, by), z_range, radius)


def sample_cloud(
    stems: list[StemCurve],
    z_range: tuple[float, float],
    per_metre: int = 6000,
    noise: float = 0.001,
    outliers: int = 40,
    seed: int = 0,
    viewpoint: np.ndarray = CAMERA,
) -> np.ndarray:
    """Points on the camera-facing half of every stem's surface between `z_range`, plus stray points."""
    rng = np.random.default_rng(seed)
    clouds = []
    for s in stems:
        n = int(per_metre * (z_range[1] - z_range[0]))
        z = rng.uniform(*z_range, n)
        axis = s.centre(z)
        towards = viewpoint[:2] - axis[:, :2]
        towards /= np.linalg.norm(towards, axis=1, keepdims=True)
        side = np.stack((-towards[:, 1], towards[:, 0]), axis=1)
        lateral = rng.uniform(-1.0, 1.0, n)  # depth pixels fall evenly across the silhouette
        offset = s.radius * (np.sqrt(1.0 - lateral**2)[:, None] * towards + lateral[:, None] * side)
        surface = axis + np.concatenate((offset, np.zeros((n, 1))), axis=1)
        clouds.append(surface + rng.normal(0.0, noise, surface.shape))
    lo = np.array([-0.6, -0.9, z_range[0]])
    hi = np.array([0.6, -0.1, z_range[1]])
    clouds.append(rng.uniform(lo, hi, (outliers, 3)))
    return np.concatenate(clouds)
