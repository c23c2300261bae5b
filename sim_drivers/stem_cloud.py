"""The raw obstacle cloud of the stems as the D415 sees it: the `cloud` of a scene file (`docs/formats.md`).

Points fall on the half of each stem's surface that faces the camera, uniformly in image space (as
depth pixels do: denser where the stem is nearer), inside the crop box around the pick point. Depth
noise grows with the square of the range along the viewing ray, as for a stereo camera; a small
fraction are outliers anywhere in the box, and a few "flying" points at the stems' silhouettes lie
between the stem and the background, as mixed depth pixels do. Stems do not shadow one another here.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from harvestd.vision.point_cloud import CropBox
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]

PIXEL_PITCH = 1.0 / 615.0  # rad between sampled depth pixels: every pixel of the D415 at 640x480 (a raw cloud)
RANGE_NOISE = 0.0025  # m of depth noise per m^2 of range (D415: ~1 mm at 0.65 m)
LATERAL_NOISE = 0.0003
OUTLIER_FRACTION = 0.015
FLYING_FRACTION = 0.004


def sample_stem_cloud(
    stems: Sequence[StemCurve],
    box: CropBox,
    camera_position: FloatArray,
    rng: np.random.Generator,
    *,
    pixel_pitch: float = PIXEL_PITCH,
    range_noise: float = RANGE_NOISE,
    outlier_fraction: float = OUTLIER_FRACTION,
    flying_fraction: float = FLYING_FRACTION,
) -> FloatArray:
    """(n, 3) base-frame points of the stems in the crop box, seen from `camera_position`."""
    camera = np.asarray(camera_position, dtype=float)
    lo, hi = box.lo, box.hi
    surfaces = []
    for stem in stems:
        z = np.linspace(lo[2], hi[2], 16)
        axis = stem.centre(z)
        if np.all((axis[:, :2] < lo[:2] - stem.radius) | (axis[:, :2] > hi[:2] + stem.radius)):
            continue
        span = float(np.linalg.norm(axis[-1] - axis[0]))
        distance = float(np.mean(np.linalg.norm(axis - camera, axis=1)))
        count = int(2.0 * stem.radius * span / (distance * pixel_pitch) ** 2)
        surfaces.append(_facing_surface(stem, lo[2], hi[2], camera, count, rng))
    surface = np.concatenate(surfaces) if surfaces else np.empty((0, 3))
    surface, edge = surface[:, :3], surface[:, 3] if len(surface) else np.empty(0)
    rays = surface - camera
    ranges = np.linalg.norm(rays, axis=1)
    rays /= np.maximum(ranges, 1e-9)[:, None]
    noisy = surface + (range_noise * ranges**2 * rng.standard_normal(len(surface)))[:, None] * rays
    noisy += rng.normal(0.0, LATERAL_NOISE, noisy.shape)

    inside = np.all((noisy >= lo) & (noisy <= hi), axis=1)
    noisy, edge, rays = noisy[inside], edge[inside], rays[inside]

    silhouette = np.flatnonzero(edge > 0.9)
    flying_count = min(int(flying_fraction * len(noisy)), len(silhouette))
    silhouette = rng.choice(silhouette, flying_count, replace=False)
    flying = noisy[silhouette] + rng.uniform(0.01, 0.4, (flying_count, 1)) * rays[silhouette]
    flying = flying[np.all((flying >= lo) & (flying <= hi), axis=1)]
    outliers = rng.uniform(lo, hi, (int(outlier_fraction * len(noisy)), 3))
    cloud = np.concatenate((noisy, flying, outliers))
    return cloud[rng.permutation(len(cloud))]


def _facing_surface(
    stem: StemCurve, z_lo: float, z_hi: float, camera: FloatArray, count: int, rng: np.random.Generator
) -> FloatArray:
    """`count` points on the camera-facing half of a stem, uniform in projected area; 4th column: how
    near the silhouette each lies (0 facing the camera, 1 at the edge)."""
    z = rng.uniform(z_lo, z_hi, count)
    axis, up = stem.centre(z), stem.tangent(z)
    towards = camera - axis
    towards -= np.sum(towards * up, axis=1, keepdims=True) * up
    towards /= np.linalg.norm(towards, axis=1, keepdims=True)
    side = np.cross(up, towards)
    lateral = rng.uniform(-1.0, 1.0, count)  # uniform across the stem's silhouette
    points = axis + stem.radius * (np.sqrt(1.0 - lateral**2)[:, None] * towards + lateral[:, None] * side)
    return np.column_stack((points, np.abs(lateral)))
