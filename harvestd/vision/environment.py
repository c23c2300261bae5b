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
5. `fit_cluster`: per cluster, the quartic curves of eq. 3. The camera sees a stem's near
   half-surface, so a least-squares fit through the points runs ~0.7 r in front of the axis; the fit
   instead finds the tube (quartic axis and radius; stems are 4-8 mm thick) whose surface passes
   through the points: robust Gauss-Newton, started from the points' curve moved the nominal radius
   away from the camera. It runs on the raw points behind the cluster's voxels (an evenly strided
   subset), in centred and scaled z for conditioning; coefficients are returned in absolute z.
   Stems that cross or converge fall in one cluster, which one thin tube does not fit: it is split
   by sequential RANSAC of near-vertical lines, each refined into a tube; what still does not split
   becomes the thicker tube holding all its points. Clusters that are not stem-like (too few points,
   too short, too tilted or too thick, e.g. a leaf or a truss) are rejected with the reason.

`build_environment_model` runs the pipeline and never raises on degenerate input: an empty or
unusable cloud gives a model with zero stems and a `reason`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence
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
_FIT_ITERATIONS = 6
_FIT_TOLERANCE = 5e-5  # m: a Gauss-Newton step this small has converged
_HUBER = 0.002  # m: residuals beyond this are down-weighted in the axis fit (noise, stray points)
_MAX_FIT_POINTS = 300  # an evenly strided subset of a cluster this large pins its eleven parameters
_RADIUS_RANGE = (0.25, 1.25)  # a thin tube's fitted radius stays within these multiples of the nominal
_RADIUS_SLABS = 8  # height slabs of a cluster for the silhouette radius
_RADIUS_SLAB_POINTS = 10  # a slab with fewer points gives no estimate
_INLIER = 0.004  # m: a point this near a tube's surface belongs to that stem
_CLAIM = 0.004  # m: points this much further out are still taken by a stem split off a cluster
_MAX_SPLIT_POINTS = 1500  # the subset of a cluster that the split works on
_MAX_SPLIT_STEMS = 6
_RANSAC_HYPOTHESES = 64  # with two equal stems in a cluster, P(no pure sample) = 0.75^64 ~ 1e-8
_RANSAC_BAND = 0.012  # m: horizontal distance from a hypothesised line that counts as support
_STRAY_FRACTION = 0.05  # a split may leave this share of the points unexplained
_JOIN_DISTANCE = 0.03  # m: pieces whose axes meet this near in the gap between them may be one stem
_JOIN_OVERLAP = 0.03  # m: pieces overlapping in z by more than this are side by side, not one above the other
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
    stems: int  # stems fitted to it: 0 (rejected), 1, or more where stems touch
    reason: str | None  # why it is not a stem, None when accepted
    fit_residual: float | None  # RMS of (horizontal distance to the axis - radius), m

    @property
    def accepted(self) -> bool:
        return self.stems > 0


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
class StemLimits:
    """What makes a cluster a stem (the `environment` configuration)."""

    nominal_radius: float
    min_points: int
    min_length: float
    max_tilt_deg: float
    max_residual: float
    max_radius: float

    @classmethod
    def from_config(cls, config: EnvironmentConfig) -> StemLimits:
        return cls(
            nominal_radius=config.stem_radius,
            min_points=config.min_stem_points,
            min_length=config.min_stem_length,
            max_tilt_deg=config.max_stem_tilt_deg,
            max_residual=config.max_fit_residual,
            max_radius=config.max_stem_radius,
        )


@dataclass(frozen=True)
class ClusterFit:
    """The stems found in one cluster (usually one), or why there are none."""

    stems: tuple[StemCurve, ...]
    reason: str | None
    residual: float | None  # RMS distance of the points from the surface of their tube, m
    members: tuple[FloatArray, ...] = ()  # the points behind each thin stem; empty for a thick tube


def fit_cluster(points: FloatArray, viewpoint: ArrayLike, limits: StemLimits) -> ClusterFit:
    """Eq. 3 for one DBSCAN cluster: one stem; several where stems cross or converge; else the tube around it all.

    Stems that touch (crossing, converging) fall in one cluster, which one thin tube does not fit:
    such a cluster is split by sequential RANSAC of near-vertical lines, each refined into a quartic
    tube. What still does not split becomes the thicker tube that holds all its points, up to
    `max_radius`: an obstacle is never dropped for being two stems in one.
    """
    eye = np.asarray(viewpoint, dtype=float)[:2]
    shape = _shape_rejection(points, limits)
    if shape is not None:
        return ClusterFit((), shape, None)
    single = _fit_tube(points, eye, limits)
    if single.is_thin(limits):
        return ClusterFit((single.stem,), None, single.residual, (points,))
    split = _split_into_tubes(points, eye, limits)
    if split:
        residual = max(fit.residual for fit in split)
        return ClusterFit(tuple(fit.stem for fit in split), None, residual, tuple(fit.points for fit in split))
    return _enclosing_tube(points, limits, single.residual)


@dataclass(frozen=True)
class _TubeFit:
    stem: StemCurve | None
    residual: float  # RMS of (horizontal distance to the axis - radius)
    points: FloatArray  # what it was fitted to
    axis: _ScaledAxis | None = None
    at_radius_limit: bool = False  # the fit wanted the thickest tube allowed

    def is_thin(self, limits: StemLimits) -> bool:
        """One stem: a tube that fits its points within `max_residual` without wanting to be thicker."""
        return self.stem is not None and self.residual <= limits.max_residual and not self.at_radius_limit

    def surface_distance(self, points: FloatArray) -> FloatArray:
        """Horizontal distance of each point from the tube's axis at its height, minus the radius."""
        assert self.axis is not None and self.stem is not None
        xy = self.axis.at(points[:, 2])
        return np.hypot(points[:, 0] - xy[:, 0], points[:, 1] - xy[:, 1]) - self.stem.radius


@dataclass(frozen=True)
class _ScaledAxis:
    """A fitted axis in the fit's own variable u = (z - mid) / half: what StemCurve.centre gives, evaluated fast."""

    coef: FloatArray  # (k, 2)
    mid: float
    half: float

    def at(self, z: FloatArray) -> FloatArray:
        """(n, 2) axis points; beyond the fitted range along the end tangents, as `StemCurve`."""
        u = (z - self.mid) / self.half
        inside = np.clip(u, -1.0, 1.0)
        value = np.zeros((len(u), 2)) + self.coef[-1]
        slope = np.zeros((len(u), 2))
        for c in self.coef[-2::-1]:  # Horner, with the derivative alongside
            slope = slope * inside[:, None] + value
            value = value * inside[:, None] + c
        return value + (u - inside)[:, None] * slope


def _shape_rejection(points: FloatArray, limits: StemLimits) -> str | None:
    n = len(points)
    if n < limits.min_points:
        return f"{n} points, fewer than {limits.min_points}"
    span = float(np.ptp(points[:, 2]))
    if span < limits.min_length:
        return f"{span * 1000:.0f} mm tall, shorter than {limits.min_length * 1000:.0f} mm"
    sample = points[:: max(1, -(-n // _MAX_FIT_POINTS))]
    axis = np.linalg.svd(sample - sample.mean(axis=0), full_matrices=False)[2][0]
    tilt = math.degrees(math.acos(min(1.0, abs(float(axis[2])))))
    if tilt > limits.max_tilt_deg:
        return f"tilted {tilt:.0f} deg from vertical, more than {limits.max_tilt_deg:.0f}"
    return None


def _fit_tube(points: FloatArray, eye_xy: FloatArray, limits: StemLimits) -> _TubeFit:
    """The quartic tube (axis and radius) whose surface passes through `points`.

    Fitted on an evenly strided subset in centred, scaled z.
    """
    n = len(points)
    if n < limits.min_points:
        return _TubeFit(None, math.inf, points)
    z0, z1 = float(points[:, 2].min()), float(points[:, 2].max())
    if z1 - z0 < limits.min_length:
        return _TubeFit(None, math.inf, points)
    sample = points[:: max(1, -(-n // _MAX_FIT_POINTS))]
    mid, half = 0.5 * (z0 + z1), 0.5 * (z1 - z0)
    degree = 4 if z1 - z0 >= _SHORT_STEM else 2
    u = (sample[:, 2] - mid) / half
    basis = np.vander(u, degree + 1, increasing=True)
    xy = sample[:, :2]
    nominal = limits.nominal_radius
    bounds = (_RADIUS_RANGE[0] * nominal, _RADIUS_RANGE[1] * nominal)
    # The points' own curve is the surface the camera saw: laterally on the axis, so it gives the
    # silhouette radius; the axis lies behind it, pi/4 R on average for depth pixels spread evenly
    # across the silhouette, which starts the fit of the axis at that radius.
    surface = basis @ np.linalg.lstsq(basis, xy, rcond=None)[0]
    silhouette = _silhouette_radius(xy, surface, u, eye_xy)
    if silhouette is None:
        coef, radius = _tube_gauss_newton(xy, basis, _behind(basis, surface, eye_xy, nominal), nominal, bounds)
        thick = radius >= bounds[1] - 1e-9
    else:
        radius = float(np.clip(silhouette, *bounds))
        thick = silhouette >= bounds[1]  # a tube this thick is likely two stems in one
        coef, _ = _tube_gauss_newton(xy, basis, _behind(basis, surface, eye_xy, 0.25 * math.pi * radius), radius, None)
    stem = StemCurve(
        coef_x=_absolute_z(coef[:, 0], mid, half),
        coef_y=_absolute_z(coef[:, 1], mid, half),
        z_range=(z0, z1),
        radius=radius,
    )
    fit = _TubeFit(stem, math.inf, points, _ScaledAxis(coef, mid, half), thick)
    residual = float(np.sqrt(np.mean(fit.surface_distance(sample) ** 2)))
    return dataclasses.replace(fit, residual=residual)


def _behind(basis: FloatArray, surface: FloatArray, eye_xy: FloatArray, depth: float) -> FloatArray:
    """Axis coefficients of the curve `depth` behind the seen surface, away from the camera."""
    away = surface - eye_xy
    away /= np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-12)
    return np.linalg.lstsq(basis, surface + depth * away, rcond=None)[0]


def _tube_gauss_newton(
    xy: FloatArray, basis: FloatArray, coef: FloatArray, radius: float, bounds: tuple[float, float] | None
) -> tuple[FloatArray, float]:
    """Refine axis coefficients (k, 2) in scaled z, and the radius when `bounds` are given, to the points.

    Iteratively reweighted Gauss-Newton on r_i = ||p_i,xy - c(z_i)|| - R with Huber weights.
    """
    k = basis.shape[1]
    free = bounds is not None
    regulariser = 1e-9 * np.eye(2 * k + free)
    for _ in range(_FIT_ITERATIONS):
        offset = xy - basis @ coef
        rho = np.maximum(np.sqrt(np.einsum("ij,ij->i", offset, offset)), 1e-9)
        residual = rho - radius
        weight = np.minimum(1.0, _HUBER / np.maximum(np.abs(residual), 1e-12))
        unit = offset / rho[:, None]
        columns = [unit[:, :1] * basis, unit[:, 1:] * basis] + ([np.ones((len(xy), 1))] if free else [])
        jac = np.concatenate(columns, axis=1)  # -d residual / d (coef, R)
        jw = jac * weight[:, None]
        step = np.linalg.solve(jw.T @ jac + regulariser, jw.T @ residual)
        coef = coef + step[: 2 * k].reshape(2, k).T
        if bounds is not None:
            radius = float(np.clip(radius + step[-1], *bounds))
        if np.max(np.abs(step)) < _FIT_TOLERANCE:
            break
    return coef, radius


def _silhouette_radius(xy: FloatArray, axis: FloatArray, u: FloatArray, eye_xy: FloatArray) -> float | None:
    """The stem radius from the points' spread across the line of sight.

    Depth pixels fall evenly across a stem's silhouette, so the lateral offsets from the axis are
    uniform in [-R, R] while depth noise acts along the line of sight, where it biases a radius fitted
    to the arc: R is the 90th percentile of |lateral| / 0.9, per slab of height and then the median
    over slabs (robust to another stem's points in a few slabs). None with too few points.
    """
    towards = eye_xy - axis
    towards /= np.maximum(np.linalg.norm(towards, axis=1, keepdims=True), 1e-12)
    offset = xy - axis
    lateral = np.abs(offset[:, 0] * towards[:, 1] - offset[:, 1] * towards[:, 0])
    slab = np.minimum(((u + 1.0) * 0.5 * _RADIUS_SLABS).astype(int), _RADIUS_SLABS - 1)
    order = np.lexsort((lateral, slab))  # by slab, then by |lateral| within it
    counts = np.bincount(slab, minlength=_RADIUS_SLABS)
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    used = counts >= _RADIUS_SLAB_POINTS
    if not used.any():
        return None
    ninetieth = lateral[order[starts[used] + (0.9 * (counts[used] - 1)).astype(int)]]
    return float(np.median(ninetieth)) / 0.9


def _split_into_tubes(points: FloatArray, eye_xy: FloatArray, limits: StemLimits) -> list[_TubeFit]:
    """Sequential RANSAC: the near-vertical line through most points, refined into a tube, its points removed, again.

    Returns the tubes when together they explain all but a stray remainder of the points, else [].
    """
    rng = np.random.default_rng(0)  # deterministic: the same cloud gives the same model
    remaining = points[:: max(1, -(-len(points) // _MAX_SPLIT_POINTS))]
    fits: list[_TubeFit] = []
    for _ in range(_MAX_SPLIT_STEMS):
        if len(remaining) < limits.min_points:
            break
        z = remaining[:, 2]
        lo, hi = np.quantile(z, (1 / 3, 2 / 3))
        low, high = np.flatnonzero(z <= lo), np.flatnonzero(z >= hi)
        if not len(low) or not len(high):
            break
        i = low[rng.integers(len(low), size=_RANSAC_HYPOTHESES)]
        j = high[rng.integers(len(high), size=_RANSAC_HYPOTHESES)]
        slope = (remaining[j, :2] - remaining[i, :2]) / np.maximum(z[j] - z[i], 1e-6)[:, None]  # (H, 2)
        line = remaining[i, None, :2] + (z[None, :] - z[i, None])[..., None] * slope[:, None, :]  # (H, n, 2)
        near = np.linalg.norm(remaining[None, :, :2] - line, axis=2) <= _RANSAC_BAND
        best = int(np.argmax(near.sum(axis=1)))
        members = remaining[near[best]]
        if len(members) < limits.min_points:
            break
        fit = _fit_tube(members, eye_xy, limits)
        if not fit.is_thin(limits):
            break
        for _ in range(2):  # re-collect the points the quartic tube explains (the line misses bows), refit
            refit = _fit_tube(remaining[np.abs(fit.surface_distance(remaining)) <= _INLIER], eye_xy, limits)
            if not refit.is_thin(limits):
                break  # it took in another stem's points: keep the fit before
            fit = refit
        fits.append(fit)
        remaining = remaining[np.abs(fit.surface_distance(remaining)) > _INLIER + _CLAIM]
    return fits if len(remaining) < max(limits.min_points, _STRAY_FRACTION * len(points)) else []


def join_fragments(
    stems: Sequence[StemCurve], members: Sequence[FloatArray], viewpoint: ArrayLike, limits: StemLimits
) -> tuple[list[StemCurve], list[FloatArray]]:
    """Stems that DBSCAN cut into pieces along their length (a sparse or strongly leaning stem), joined.

    A short piece extrapolates badly along its end tangent, so two pieces one above the other whose
    axes meet within `_JOIN_DISTANCE` in the gap between them are refitted as one tube, kept when that
    tube is thin. Greedy, nearest gap first.
    """
    eye = np.asarray(viewpoint, dtype=float)[:2]
    stems, members = list(stems), list(members)
    joined = True
    while joined:
        joined = False
        pairs = []
        for i, j in itertools.permutations(range(len(stems)), 2):
            below, above = stems[i], stems[j]
            gap = above.z_range[0] - below.z_range[1]
            if gap < -_JOIN_OVERLAP:
                continue
            z = 0.5 * (above.z_range[0] + below.z_range[1])
            apart = float(np.linalg.norm(below.centre(z)[:2] - above.centre(z)[:2]))
            if apart <= _JOIN_DISTANCE:
                pairs.append((gap, i, j))
        for _, i, j in sorted(pairs):
            fit = _fit_tube(np.concatenate((members[i], members[j])), eye, limits)
            if fit.is_thin(limits):
                stems[i], members[i] = fit.stem, fit.points  # type: ignore[assignment]
                del stems[j], members[j]
                joined = True
                break
    return stems, members


def _enclosing_tube(points: FloatArray, limits: StemLimits, thin_residual: float) -> ClusterFit:
    """The tube around the points' own quartic curve that holds them all, or a rejection when too thick."""
    z0, z1 = float(points[:, 2].min()), float(points[:, 2].max())
    mid, half = 0.5 * (z0 + z1), 0.5 * (z1 - z0)
    degree = 4 if z1 - z0 >= _SHORT_STEM else 2
    basis = np.vander((points[:, 2] - mid) / half, degree + 1, increasing=True)
    coef = np.linalg.lstsq(basis, points[:, :2], rcond=None)[0]
    offset = points[:, :2] - basis @ coef
    radius = float(np.sqrt(np.einsum("ij,ij->i", offset, offset)).max()) + limits.nominal_radius
    if radius > limits.max_radius:
        return ClusterFit((), f"{2000 * radius:.0f} mm thick, more than {2000 * limits.max_radius:.0f} mm", None)
    stem = StemCurve(_absolute_z(coef[:, 0], mid, half), _absolute_z(coef[:, 1], mid, half), (z0, z1), radius)
    return ClusterFit((stem,), None, thin_residual)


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
    limits = StemLimits.from_config(config)
    thin: list[StemCurve] = []
    thin_members: list[FloatArray] = []
    thick: list[StemCurve] = []
    reports: list[ClusterReport] = []
    for label in range(clusters):
        members = cropped[order[bounds[label] : bounds[label + 1]]]
        fit = fit_cluster(members, eye, limits)
        span = float(np.ptp(members[:, 2])) if len(members) else 0.0
        reports.append(ClusterReport(label, len(members), span, len(fit.stems), fit.reason, fit.residual))
        if fit.members:
            thin.extend(fit.stems)
            thin_members.extend(fit.members)
        else:
            thick.extend(fit.stems)
    thin, _ = join_fragments(thin, thin_members, eye, limits)
    stems = thin + thick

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
