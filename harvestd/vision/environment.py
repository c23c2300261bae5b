"""The environment model of the paper's section 1.1: the obstacle cloud around `P_d` to stem curves.

Pipeline (each stage a small function, reusable and tested alone):

1. `crop_box`: pass-through box of `environment.crop_half_extent` around the pick point.
2. `voxel_filter`: one centroid per `voxel_size` cube, with the number of raw points behind it. It
   comes before the radius filter and DBSCAN because the later stages scale with the point count and
   a stem cloud after it is a few thousand points.
3. `radius_outlier_filter`: drops centroids with fewer than `outlier_min_neighbours` raw points
   (weights of the voxel step) within `outlier_radius`, i.e. the raw cloud's radius filter evaluated
   at voxel resolution.
4. `dbscan_anisotropic`: DBSCAN with the distance of eq. 2,
   `dis(p, q) = ||p - q||_2 + beta (|p_x - q_x| + |p_y - q_y|)`. Exact and fast: candidate pairs come
   from a k-d tree on coordinates with x, y scaled by (1 + beta) and radius eps (the scaled norm is
   never above eq. 2, so no neighbour is missed), pairs whose exact eq. 2 distance exceeds eps are
   dropped, and DBSCAN runs on the sparse neighbour graph (core points, their connected components,
   border points joined to their nearest core).
5. `fit_stem`: per cluster, the quartic curves of eq. 3. The camera sees a stem's near half-surface,
   so a least-squares fit through the points runs ~0.7 r in front of the axis; the fit instead finds
   the axis whose horizontal distance to every point is the stem radius (robust Gauss-Newton on the
   ten coefficients, started from the surface fit moved r away from the camera). It is fitted on the
   raw points behind the cluster's voxels, in centred and scaled z for conditioning, and returned in
   absolute z. Clusters that are not stem-like (too few points, too short, too tilted, or a poor
   fit, e.g. a leaf or a truss) are rejected with the reason.

`build_environment_model` runs the pipeline and never raises on degenerate input: an empty or
unusable cloud gives a model with zero stems and a `reason`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from harvestd.config import EnvironmentConfig
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

NOISE = -1  # DBSCAN label of points in no cluster
_FIT_ITERATIONS = 12
_HUBER = 0.002  # m: residuals beyond this are down-weighted in the axis fit (noise, stray points)
_MAX_FIT_POINTS = 400  # an evenly strided subset of a cluster this large pins its ten coefficients
_SHORT_STEM = 0.12  # m: clusters shorter than this get a quadratic, not a quartic (too little to pin x^4)


def anisotropic_distance(p: ArrayLike, q: ArrayLike, beta: float) -> FloatArray:
    """Eq. 2 between points (broadcasting over leading axes)."""
    d = np.asarray(p, dtype=float) - np.asarray(q, dtype=float)
    return np.linalg.norm(d, axis=-1) + beta * (np.abs(d[..., 0]) + np.abs(d[..., 1]))


def crop_box(points: FloatArray, centre: FloatArray, half_extent: ArrayLike) -> FloatArray:
    """The points within the axis-aligned box `centre ± half_extent`."""
    lo = np.asarray(centre, dtype=float) - np.asarray(half_extent, dtype=float)
    hi = np.asarray(centre, dtype=float) + np.asarray(half_extent, dtype=float)
    inside = (points >= lo) & (points <= hi)
    return points[inside[:, 0] & inside[:, 1] & inside[:, 2]]


@dataclass(frozen=True)
class VoxelGrid:
    """Voxel centroids, how many raw points each holds, and each raw point's voxel."""

    centroids: FloatArray  # (m, 3)
    counts: IntArray  # (m,)
    voxel_of_point: IntArray  # (n,) index into centroids


def voxel_filter(points: FloatArray, voxel_size: float) -> VoxelGrid:
    """One centroid per occupied cube of edge `voxel_size`."""
    if len(points) == 0:
        return VoxelGrid(np.empty((0, 3)), np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64))
    cells = np.floor(points / voxel_size).astype(np.int64)
    cells -= cells.min(axis=0)
    size = cells.max(axis=0) + 1
    keys = (cells[:, 0] * size[1] + cells[:, 1]) * size[2] + cells[:, 2]
    _, voxel_of_point, counts = np.unique(keys, return_inverse=True, return_counts=True)
    centroids = np.stack([np.bincount(voxel_of_point, points[:, j]) / counts for j in range(3)], axis=1)
    return VoxelGrid(centroids, counts.astype(np.int64), voxel_of_point.astype(np.int64))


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
    neighbours = w - 1
    neighbours = neighbours + np.bincount(pairs[:, 0], w[pairs[:, 1]], minlength=n).astype(np.int64)
    neighbours = neighbours + np.bincount(pairs[:, 1], w[pairs[:, 0]], minlength=n).astype(np.int64)
    return neighbours >= min_neighbours


def anisotropic_neighbour_pairs(points: FloatArray, eps: float, beta: float) -> tuple[IntArray, IntArray, FloatArray]:
    """The pairs i < j with eq. 2 distance <= eps, and their distances."""
    scale = np.array([1.0 + beta, 1.0 + beta, 1.0])
    tree = cKDTree(points * scale, balanced_tree=False, compact_nodes=False)
    pairs = tree.query_pairs(eps, output_type="ndarray")
    d = points[pairs[:, 0]] - points[pairs[:, 1]]
    dist = np.sqrt(np.einsum("ij,ij->i", d, d)) + beta * (np.abs(d[:, 0]) + np.abs(d[:, 1]))
    keep = dist <= eps
    return pairs[keep, 0], pairs[keep, 1], dist[keep]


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
    both = core[i] & core[j]
    graph = sp.coo_matrix((np.ones(np.count_nonzero(both), dtype=np.int8), (i[both], j[both])), shape=(n, n))
    _, component = connected_components(graph, directed=False)
    core_index = np.flatnonzero(core)
    _, labels[core_index] = np.unique(component[core_index], return_inverse=True)
    one = core[i] != core[j]
    border = np.where(core[i[one]], j[one], i[one])
    anchor = np.where(core[i[one]], i[one], j[one])
    order = np.lexsort((dist[one], border))
    border, anchor = border[order], anchor[order]
    first = np.ones(len(border), dtype=bool)
    first[1:] = border[1:] != border[:-1]
    labels[border[first]] = labels[anchor[first]]
    return labels


@dataclass(frozen=True)
class ClusterReport:
    """One DBSCAN cluster and what became of it."""

    label: int
    points: int  # raw points behind the cluster's voxels
    z_span: float
    accepted: bool
    reason: str | None  # why it is not a stem, None when accepted
    fit_residual: float | None  # RMS of (horizontal distance to the axis - radius), m


@dataclass(frozen=True)
class EnvironmentDiagnostics:
    raw_points: int
    cropped_points: int
    voxels: int
    inlier_voxels: int
    noise_voxels: int
    clusters: tuple[ClusterReport, ...]


@dataclass(frozen=True)
class EnvironmentModel:
    """The stems around a pick point, the filtered cloud they come from and how the pipeline went."""

    pick_point: FloatArray
    stems: tuple[StemCurve, ...]
    points: FloatArray  # inlier voxel centroids (m, 3)
    labels: IntArray  # their DBSCAN labels (m,)
    diagnostics: EnvironmentDiagnostics
    reason: str | None  # why there are no stems, None when there are some


@dataclass(frozen=True)
class StemFit:
    stem: StemCurve | None
    reason: str | None
    residual: float | None


def fit_stem(
    points: FloatArray,
    radius: float,
    viewpoint: FloatArray,
    *,
    min_points: int,
    min_length: float,
    max_tilt_deg: float,
    max_residual: float,
    max_radius: float,
) -> StemFit:
    """Eq. 3 for one cluster: the stem axis x(z), y(z) whose tube of `radius` passes through the points.

    A cluster the thin tube does not fit within `max_residual` (RMS) gets the thicker tube that holds
    all its points, up to `max_radius`: an obstacle is never dropped for being two stems in one.
    """
    n = len(points)
    if n < min_points:
        return StemFit(None, f"{n} points, fewer than {min_points}", None)
    z0, z1 = float(points[:, 2].min()), float(points[:, 2].max())
    if z1 - z0 < min_length:
        return StemFit(None, f"{(z1 - z0) * 1000:.0f} mm tall, shorter than {min_length * 1000:.0f} mm", None)
    sample = points[:: max(1, -(-n // _MAX_FIT_POINTS))]
    axis = np.linalg.svd(sample - sample.mean(axis=0), full_matrices=False)[2][0]
    tilt = math.degrees(math.acos(min(1.0, abs(float(axis[2])))))
    if tilt > max_tilt_deg:
        return StemFit(None, f"tilted {tilt:.0f} deg from vertical, more than {max_tilt_deg:.0f}", None)

    mid, half = 0.5 * (z0 + z1), 0.5 * (z1 - z0)
    degree = 4 if z1 - z0 >= _SHORT_STEM else 2
    basis = np.vander((sample[:, 2] - mid) / half, degree + 1, increasing=True)
    coef, residual = _axis_fit(sample[:, :2], basis, radius, np.asarray(viewpoint, dtype=float)[:2])
    tube = radius
    if not math.isfinite(residual) or residual > max_residual:
        # Not one thin stem (two stems too close to split, a stem with a side shoot): the tube around the
        # points' mean curve that holds them all, when it is still stem-like.
        coef = np.linalg.lstsq(basis, sample[:, :2], rcond=None)[0]
        offset = sample[:, :2] - basis @ coef
        tube = float(np.sqrt(np.einsum("ij,ij->i", offset, offset)).max()) + radius
        if tube > max_radius:
            return StemFit(None, f"{2000 * tube:.0f} mm thick, more than {2000 * max_radius:.0f} mm", residual)
    stem = StemCurve(
        coef_x=_absolute_z(coef[:, 0], mid, half),
        coef_y=_absolute_z(coef[:, 1], mid, half),
        z_range=(z0, z1),
        radius=tube,
    )
    return StemFit(stem, None, residual)


def _axis_fit(xy: FloatArray, basis: FloatArray, radius: float, eye_xy: FloatArray) -> tuple[FloatArray, float]:
    """Coefficients (k, 2) in scaled z of the axis at horizontal distance `radius` from every point, and the RMS.

    Iteratively reweighted Gauss-Newton on r_i = ||p_i,xy - c(z_i)|| - radius with Huber weights,
    started on the camera's far side of the points (the near side is what the camera saw).
    """
    k = basis.shape[1]
    coef = np.linalg.lstsq(basis, xy, rcond=None)[0]  # the surface the camera saw
    surface = basis @ coef
    away = surface - eye_xy
    away /= np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-12)
    coef = np.linalg.lstsq(basis, surface + radius * away, rcond=None)[0]
    regulariser = 1e-9 * np.eye(2 * k)
    for _ in range(_FIT_ITERATIONS):
        offset = xy - basis @ coef
        rho = np.maximum(np.sqrt(np.einsum("ij,ij->i", offset, offset)), 1e-9)
        residual = rho - radius
        weight = np.minimum(1.0, _HUBER / np.maximum(np.abs(residual), 1e-12))
        unit = offset / rho[:, None]
        jac = np.concatenate((unit[:, :1] * basis, unit[:, 1:] * basis), axis=1)  # -d residual / d coef
        jw = jac * weight[:, None]
        step = np.linalg.solve(jw.T @ jac + regulariser, jw.T @ residual)
        coef = coef + step.reshape(2, k).T
        if np.max(np.abs(step)) < 1e-6:
            break
    offset = xy - basis @ coef
    residual = np.sqrt(np.einsum("ij,ij->i", offset, offset)) - radius
    return coef, float(np.sqrt(np.mean(residual * residual)))


def _absolute_z(coef_scaled: FloatArray, mid: float, half: float) -> tuple[float, float, float, float, float]:
    """Coefficients of sum c_k ((z - mid) / half)^k as a quartic in absolute z (binomial expansion)."""
    coef = [0.0] * 5
    for k, c in enumerate(coef_scaled):
        for j in range(k + 1):
            coef[j] += float(c) * math.comb(k, j) * (-mid) ** (k - j) / half**k
    return tuple(coef)  # type: ignore[return-value]


def build_environment_model(
    cloud: ArrayLike, pick_point: ArrayLike, config: EnvironmentConfig, viewpoint: ArrayLike
) -> EnvironmentModel:
    """Stems around `pick_point` from a raw obstacle cloud (n, 3), base frame; `viewpoint` is the camera position."""
    points = np.asarray(cloud, dtype=float).reshape(-1, 3)
    if not np.isfinite(points).all():
        points = points[np.isfinite(points).all(axis=1)]
    centre = np.asarray(pick_point, dtype=float)
    eye = np.asarray(viewpoint, dtype=float)
    cropped = crop_box(points, centre, config.crop_half_extent)
    grid = voxel_filter(cropped, config.voxel_size)
    inlier = radius_outlier_filter(grid.centroids, config.outlier_radius, config.outlier_min_neighbours, grid.counts)
    voxels = grid.centroids[inlier]
    labels = dbscan_anisotropic(voxels, config.dbscan_eps, config.dbscan_min_samples, config.beta)

    # Raw points behind each inlier voxel, grouped by the voxel's cluster.
    voxel_label = np.full(len(grid.centroids), NOISE, dtype=np.int64)
    voxel_label[np.flatnonzero(inlier)] = labels
    point_label = voxel_label[grid.voxel_of_point]
    order = np.argsort(point_label, kind="stable")
    clusters = int(labels.max(initial=NOISE)) + 1
    bounds = np.searchsorted(point_label[order], np.arange(clusters + 1))
    stems: list[StemCurve] = []
    reports: list[ClusterReport] = []
    for label in range(clusters):
        members = cropped[order[bounds[label] : bounds[label + 1]]]
        fit = fit_stem(
            members,
            config.stem_radius,
            eye,
            min_points=config.min_stem_points,
            min_length=config.min_stem_length,
            max_tilt_deg=config.max_stem_tilt_deg,
            max_residual=config.max_fit_residual,
            max_radius=config.max_stem_radius,
        )
        span = float(np.ptp(members[:, 2])) if len(members) else 0.0
        reports.append(ClusterReport(label, len(members), span, fit.stem is not None, fit.reason, fit.residual))
        if fit.stem is not None:
            stems.append(fit.stem)

    diagnostics = EnvironmentDiagnostics(
        raw_points=len(points),
        cropped_points=len(cropped),
        voxels=len(grid.centroids),
        inlier_voxels=len(voxels),
        noise_voxels=int(np.count_nonzero(labels == NOISE)),
        clusters=tuple(reports),
    )
    return EnvironmentModel(
        pick_point=centre,
        stems=tuple(sorted(stems, key=lambda s: float(s.centre(centre[2])[0]))),
        points=voxels,
        labels=labels,
        diagnostics=diagnostics,
        reason=None if stems else _no_stem_reason(diagnostics),
    )


def _no_stem_reason(d: EnvironmentDiagnostics) -> str:
    if d.raw_points == 0:
        return "the cloud has no points"
    if d.cropped_points == 0:
        return "no points in the crop box around the pick point"
    if d.inlier_voxels == 0:
        return "every point is an outlier of the radius filter"
    if not d.clusters:
        return "DBSCAN found no cluster (all points are noise)"
    rejected = "; ".join(f"cluster {c.label}: {c.reason}" for c in d.clusters)
    return f"no cluster is stem-like ({rejected})"
