"""The obstacle cloud around the pick point, cleaned and clustered (stages 1-4 of the environment model,
`environment.py`): the crop box, the voxel filter, the radius outlier filter and DBSCAN with eq. 2's
anisotropic distance."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from harvestd.config import EnvironmentConfig

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
NOISE = -1  # DBSCAN label of points in no cluster


def anisotropic_distance(p: ArrayLike, q: ArrayLike, beta: float) -> FloatArray:
    """Eq. 2 between points (broadcasting over leading axes)."""
    d = np.asarray(p, dtype=float) - np.asarray(q, dtype=float)
    return np.linalg.norm(d, axis=-1) + beta * (np.abs(d[..., 0]) + np.abs(d[..., 1]))


@dataclass(frozen=True)
class CropBox:
    """The pass-through box around a pick point: `crop_half_extent` either side of it, reaching towards the
    arm (+y) at least to `crop_front_y`, so that what stands between the arm and a pick deep in the row
    is seen. Outside it the stem model knows nothing."""

    lo: FloatArray  # (3,)
    hi: FloatArray  # (3,)

    @classmethod
    def around(cls, pick_point: ArrayLike, config: EnvironmentConfig) -> CropBox:
        centre = np.asarray(pick_point, dtype=float).reshape(3)
        half = np.asarray(config.crop_half_extent, dtype=float)
        lo, hi = centre - half, centre + half
        hi[1] = max(hi[1], config.crop_front_y)
        return cls(lo, hi)

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        p = np.asarray(points, dtype=float)
        return np.all((p >= self.lo) & (p <= self.hi), axis=-1)


def crop_box(points: FloatArray, box: CropBox) -> FloatArray:
    """The points within the box."""
    return points.take(np.flatnonzero(box.contains(points)), axis=0)


@dataclass(frozen=True)
class VoxelGrid:
    """Voxel centroids, how many raw points each holds, and each raw point's voxel."""

    centroids: FloatArray  # (m, 3)
    counts: IntArray  # (m,)
    voxel_of_point: IntArray  # (n,) index into centroids


def voxel_filter(points: FloatArray, voxel_size: float) -> VoxelGrid:
    """One centroid per occupied cube of edge `voxel_size`, in the order of the cubes' (x, y, z) cell indices."""
    n = len(points)
    if n == 0:
        return VoxelGrid(np.empty((0, 3)), np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64))
    key = np.zeros(n, dtype=np.int64)
    for axis in range(3):
        cell = np.floor(points[:, axis] / voxel_size).astype(np.int64)
        low = int(cell.min())
        key = key * (int(cell.max()) - low + 1) + (cell - low)
    order, starts = stable_groups(key)
    counts = np.diff(starts, append=n)
    voxel_of_point = np.empty(n, dtype=np.int64)
    voxel_of_point[order] = np.repeat(np.arange(len(starts)), counts)
    centroids = np.stack([np.bincount(voxel_of_point, points[:, j]) / counts for j in range(3)], axis=1)
    return VoxelGrid(centroids, counts, voxel_of_point)


def stable_groups(keys: IntArray) -> tuple[IntArray, IntArray]:
    """The indices that sort non-negative integer `keys` stably, and where each run of equal keys starts among them.

    One sort of the keys with each point's index packed below them beats a stable argsort several times.
    """
    n = len(keys)
    bits = max(1, (n - 1).bit_length())
    if int(keys.max()) < 1 << (62 - bits):
        packed = np.sort((keys << bits) | np.arange(n))
        order = packed & ((1 << bits) - 1)
        sorted_keys = packed >> bits
    else:
        order = np.argsort(keys, kind="stable")
        sorted_keys = keys[order]
    first = np.empty(n, dtype=bool)
    first[0] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
    return order, np.flatnonzero(first)


def radius_outlier_filter(
    points: FloatArray, radius: float, min_neighbours: int, weights: IntArray | None = None
) -> NDArray[np.bool_]:
    """Mask of points with at least `min_neighbours` others within `radius`.

    With `weights` (raw points per voxel centroid) a centroid counts its own raw points beyond the
    first and all those of centroids within `radius`.
    """
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=bool)
    w = np.ones(n, dtype=np.int64) if weights is None else np.asarray(weights, dtype=np.int64)
    pairs = cKDTree(points, balanced_tree=False, compact_nodes=False).query_pairs(radius, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    neighbours = w - 1
    neighbours = neighbours + np.bincount(i, w[j], minlength=n).astype(np.int64)
    neighbours = neighbours + np.bincount(j, w[i], minlength=n).astype(np.int64)
    return neighbours >= min_neighbours


def anisotropic_neighbour_pairs(points: FloatArray, eps: float, beta: float) -> tuple[IntArray, IntArray, FloatArray]:
    """The pairs i < j with eq. 2 distance <= eps, and their distances."""
    scale = np.array([1.0 + beta, 1.0 + beta, 1.0])
    tree = cKDTree(points * scale, balanced_tree=False, compact_nodes=False)
    pairs = tree.query_pairs(eps, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    x, y, z = np.ascontiguousarray(points.T)
    dx, dy, dz = x[i] - x[j], y[i] - y[j], z[i] - z[j]
    dist = np.sqrt(dx * dx + dy * dy + dz * dz) + beta * (np.abs(dx) + np.abs(dy))
    keep = np.flatnonzero(dist <= eps)
    return i[keep], j[keep], dist[keep]


def dbscan_anisotropic(points: FloatArray, eps: float, min_samples: int, beta: float) -> IntArray:
    """DBSCAN labels (NOISE for noise) under eq. 2.

    As in sklearn, a point counts itself among its neighbours. Core points in one connected
    component of the core-core graph form a cluster; a border point (not core, a core within eps)
    joins the cluster of its nearest core point, which makes the labels independent of point order.
    """
    n = len(points)
    labels = np.full(n, NOISE, dtype=np.int64)
    if n == 0:
        return labels
    i, j, dist = anisotropic_neighbour_pairs(points, eps, beta)
    core = np.bincount(i, minlength=n) + np.bincount(j, minlength=n) + 1 >= min_samples
    if not core.any():
        return labels
    core_i, core_j = core[i], core[j]
    both = core_i & core_j
    graph = sp.csr_matrix((np.ones(np.count_nonzero(both), dtype=np.int8), (i[both], j[both])), shape=(n, n))
    _, component = connected_components(graph, directed=False)
    core_index = np.flatnonzero(core)
    _, labels[core_index] = np.unique(component[core_index], return_inverse=True)
    one = core_i != core_j
    border = np.where(core_i[one], j[one], i[one])
    anchor = np.where(core_i[one], i[one], j[one])
    order = np.lexsort((dist[one], border))
    border, anchor = border[order], anchor[order]
    first = np.ones(len(border), dtype=bool)
    first[1:] = border[1:] != border[:-1]
    labels[border[first]] = labels[anchor[first]]
    return labels
