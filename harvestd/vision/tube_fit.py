"""Stem tubes fitted to the clusters (stage 5 of the environment model, `environment.py`): eq. 3's quartic
axes with a radius, found as the tube whose near surface passes through the points, clusters of
several stems split by RANSAC, pieces one above the other joined."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.config import EnvironmentConfig
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
_DEGREE = 4  # eq. 3: quartic x(z), y(z)
_SHORT_DEGREE = 2  # what a cluster shorter than _SHORT_STEM gets
_FIT_ITERATIONS = 6
_FIT_TOLERANCE = 5e-5  # m: a Gauss-Newton step this small has converged
_REGULARISER = 1e-9  # on the normal equations: a degenerate subset gives a poor fit, never a singular matrix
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
_JOIN_DISTANCE = 0.03  # m: pieces one above the other whose axes meet this near (see `join_fragments`) may be one stem
_JOIN_DEPTH = 0.03  # m: ... compared this far inside each piece's end (where its own points pin it)
_JOIN_OVERLAP = 0.03  # m: pieces overlapping in z by more than this are side by side, not one above the other
_SHORT_STEM = 0.12  # m: clusters shorter than this get a quadratic, not a quartic (too little to pin x^4)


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


@dataclass(frozen=True)
class PointSet:
    """A cluster's (or a stem's) raw points, their height range and the evenly strided subset that fits read."""

    points: FloatArray
    sample: FloatArray
    z0: float
    z1: float

    @classmethod
    def of(cls, points: FloatArray) -> PointSet:
        if len(points) == 0:
            return cls(points, points, 0.0, 0.0)
        z = points[:, 2]
        return cls(points, points[:: max(1, -(-len(points) // _MAX_FIT_POINTS))], float(z.min()), float(z.max()))

    @property
    def span(self) -> float:
        return self.z1 - self.z0


def fit_cluster(points: FloatArray, viewpoint: ArrayLike, limits: StemLimits) -> ClusterFit:
    """Eq. 3 for one DBSCAN cluster: one stem; several where stems cross or converge; else the tube around it all.

    Stems that touch (crossing, converging) fall in one cluster, which one thin tube does not fit:
    such a cluster is split by sequential RANSAC of near-vertical lines, each refined into a quartic
    tube. What still does not split becomes the thicker tube that holds all its points, up to
    `max_radius`: an obstacle is never dropped for being two stems in one.
    """
    eye = np.asarray(viewpoint, dtype=float)[:2]
    return fit_clusters([PointSet.of(np.asarray(points, dtype=float))], eye, limits)[0]


def fit_clusters(clusters: Sequence[PointSet], eye_xy: FloatArray, limits: StemLimits) -> list[ClusterFit]:
    """`fit_cluster` for every cluster of a cloud, the stem-like ones fitted in one batch."""
    rejections = _shape_rejections(clusters, limits)
    candidates = [c for c, reason in zip(clusters, rejections, strict=True) if reason is None]
    singles = iter(_fit_tubes(candidates, eye_xy, limits))
    fits = []
    for cluster, reason in zip(clusters, rejections, strict=True):
        if reason is not None:
            fits.append(ClusterFit((), reason, None))
            continue
        single = next(singles)
        stem = single.thin_stem(limits)
        if stem is not None:
            fits.append(ClusterFit((stem,), None, single.residual, (cluster.points,)))
            continue
        split = _split_into_tubes(cluster.points, eye_xy, limits)
        if split:
            residual = max(fit.residual for fit in split)
            stems = tuple(f.stem for f in split if f.stem is not None)  # all of them: split tubes are thin
            fits.append(ClusterFit(stems, None, residual, tuple(f.points for f in split)))
        else:
            fits.append(_enclosing_tube(cluster.points, limits, single.residual))
    return fits


@dataclass(frozen=True)
class _TubeFit:
    stem: StemCurve | None
    residual: float  # RMS of (horizontal distance to the axis - radius)
    points: FloatArray  # what it was fitted to
    axis: _ScaledAxis | None = None
    at_radius_limit: bool = False  # the fit wanted the thickest tube allowed

    def thin_stem(self, limits: StemLimits) -> StemCurve | None:
        """The stem when the tube is one: it fits its points within `max_residual` without wanting to be thicker."""
        thin = self.residual <= limits.max_residual and not self.at_radius_limit
        return self.stem if thin else None

    def is_thin(self, limits: StemLimits) -> bool:
        return self.thin_stem(limits) is not None

    def surface_distance(self, points: FloatArray) -> FloatArray:
        """Horizontal distance of each point from the tube's axis at its height, minus the radius."""
        assert self.axis is not None and self.stem is not None
        x, y = self.axis.at(points[:, 2])
        return np.hypot(points[:, 0] - x, points[:, 1] - y) - self.stem.radius


@dataclass(frozen=True)
class _ScaledAxis:
    """A fitted axis in the fit's own variable u = (z - mid) / half: what StemCurve.centre gives, evaluated fast."""

    coef: FloatArray  # (k, 2)
    mid: float
    half: float

    def at(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        """x and y of the axis at heights `z`; beyond the fitted range along the end tangents, as `StemCurve`."""
        u = (z - self.mid) / self.half
        inside = np.clip(u, -1.0, 1.0)
        beyond = u - inside
        xy = []
        for c in self.coef.T:  # Horner, with the derivative alongside
            value, slope = np.full_like(u, c[-1]), np.zeros_like(u)
            for ck in c[-2::-1]:
                slope = slope * inside + value
                value = value * inside + ck
            xy.append(value + beyond * slope)
        return xy[0], xy[1]


def _shape_rejections(clusters: Sequence[PointSet], limits: StemLimits) -> list[str | None]:
    """Why each cluster is not stem-like (too few points, too short, too tilted), None where it may be a stem."""
    reasons: list[str | None] = []
    for cluster in clusters:
        n = len(cluster.points)
        if n < limits.min_points:
            reasons.append(f"{n} points, fewer than {limits.min_points}")
        elif cluster.span < limits.min_length:
            reasons.append(f"{cluster.span * 1000:.0f} mm tall, shorter than {limits.min_length * 1000:.0f} mm")
        else:
            reasons.append(None)
    upright = [k for k, reason in enumerate(reasons) if reason is None]
    if upright:
        (x, y, z), valid, count = _padded([clusters[k].sample for k in upright])
        centred = np.stack([(v - (v.sum(axis=1) / count)[:, None]) * valid for v in (x, y, z)], axis=1)  # (C, 3, N)
        axis = np.linalg.eigh(centred @ centred.transpose(0, 2, 1))[1][:, :, -1]  # principal axis of each sample
        for k, axis_z in zip(upright, np.abs(axis[:, 2]), strict=True):
            tilt = math.degrees(math.acos(min(1.0, float(axis_z))))
            if tilt > limits.max_tilt_deg:
                reasons[k] = f"tilted {tilt:.0f} deg from vertical, more than {limits.max_tilt_deg:.0f}"
    return reasons


def _padded(samples: Sequence[FloatArray]) -> tuple[FloatArray, FloatArray, FloatArray]:
    """x, y, z (3, C, N) of C samples padded with zeros to the longest; weights (C, N), 1 on a point; point counts."""
    count = np.array([len(s) for s in samples], dtype=float)
    coords = np.zeros((len(samples), int(count.max()), 3))
    for k, s in enumerate(samples):
        coords[k, : len(s)] = s
    valid = (np.arange(coords.shape[1]) < count[:, None]).astype(float)
    return np.ascontiguousarray(coords.transpose(2, 0, 1)), valid, count


def _fit_tube(points: FloatArray, eye_xy: FloatArray, limits: StemLimits) -> _TubeFit:
    return _fit_tubes([PointSet.of(points)], eye_xy, limits)[0]


def _fit_tubes(sets: Sequence[PointSet], eye_xy: FloatArray, limits: StemLimits) -> list[_TubeFit]:
    """For each point set, the quartic tube (axis and radius) whose surface passes through its points.

    All sets in one batch, each on its evenly strided subset in centred, scaled z. The points' own
    curve is the surface the camera saw: laterally on the axis, so it gives the silhouette radius; the
    axis lies behind it, pi/4 R on average for depth pixels spread evenly across the silhouette, which
    starts the fit of the axis at that radius. Without a silhouette estimate the radius is fitted too.
    """
    fits = [_TubeFit(None, math.inf, s.points) for s in sets]
    usable = [k for k, s in enumerate(sets) if len(s.points) >= limits.min_points and s.span >= limits.min_length]
    if not usable:
        return fits
    chosen = [sets[k] for k in usable]
    (x, y, z), valid, count = _padded([s.sample for s in chosen])
    z0, z1 = np.array([s.z0 for s in chosen]), np.array([s.z1 for s in chosen])
    mid, half = 0.5 * (z0 + z1), 0.5 * (z1 - z0)
    degree = np.where(z1 - z0 >= _SHORT_STEM, _DEGREE, _SHORT_DEGREE)
    u = (z - mid[:, None]) / half[:, None] * valid
    basis = _basis(u, valid, degree)
    xy = np.stack((x, y), axis=2)
    transposed = basis.transpose(0, 2, 1)
    fit_lines = np.linalg.solve(transposed @ basis + _REGULARISER * np.eye(_DEGREE + 1), transposed)  # (C, 5, N)
    surface = basis @ (fit_lines @ xy)
    nominal = limits.nominal_radius
    bounds = (_RADIUS_RANGE[0] * nominal, _RADIUS_RANGE[1] * nominal)
    silhouette = _silhouette_radii(xy, surface, u, valid, eye_xy)
    free = np.isnan(silhouette)
    radius = np.where(free, nominal, np.clip(silhouette, *bounds))
    start = fit_lines @ _behind(surface, eye_xy, np.where(free, nominal, 0.25 * math.pi * radius))
    coef, radius = _tube_gauss_newton(xy, valid, basis, start, radius, free, bounds)
    thick = np.where(free, radius >= bounds[1] - 1e-9, silhouette >= bounds[1])  # likely two stems in one
    centre = basis @ coef
    distance = np.hypot(x - centre[..., 0], y - centre[..., 1]) - radius[:, None]
    residual = np.sqrt(np.sum(distance * distance * valid, axis=1) / count)
    for k, s in enumerate(chosen):
        scaled = coef[k, : degree[k] + 1]
        stem = StemCurve(
            coef_x=_absolute_z(scaled[:, 0], mid[k], half[k]),
            coef_y=_absolute_z(scaled[:, 1], mid[k], half[k]),
            z_range=(s.z0, s.z1),
            radius=float(radius[k]),
        )
        axis = _ScaledAxis(scaled, float(mid[k]), float(half[k]))
        fits[usable[k]] = _TubeFit(stem, float(residual[k]), s.points, axis, bool(thick[k]))
    return fits


def _basis(u: FloatArray, valid: FloatArray, degree: IntArray) -> FloatArray:
    """(C, N, 5) powers u^0..u^4 of each set's scaled heights, zero on padding and above the set's degree."""
    powers = [valid]
    for _ in range(_DEGREE):
        powers.append(powers[-1] * u)  # repeated products, as np.vander forms them
    used = np.arange(_DEGREE + 1) <= degree[:, None]
    return np.stack(powers, axis=2) * used[:, None, :]


def _behind(surface: FloatArray, eye_xy: FloatArray, depth: FloatArray) -> FloatArray:
    """The seen surface (C, N, 2) moved `depth` (C,) away from the camera."""
    away = surface - eye_xy
    away /= np.maximum(np.sqrt(away[..., :1] ** 2 + away[..., 1:] ** 2), 1e-12)
    return surface + depth[:, None, None] * away


def _tube_gauss_newton(
    xy: FloatArray,
    valid: FloatArray,
    basis: FloatArray,
    coef: FloatArray,
    radius: FloatArray,
    free: NDArray[np.bool_],
    bounds: tuple[float, float],
) -> tuple[FloatArray, FloatArray]:
    """Refine axis coefficients (C, 5, 2) in scaled z, and the radius where `free`, to the points.

    Iteratively reweighted Gauss-Newton on r_i = ||p_i,xy - c(z_i)|| - R with Huber weights. Basis
    columns above a set's degree are zero and the radius column of a fixed radius too, so the
    regulariser keeps those parameters where they are. A set stops moving once its step is below
    the tolerance; the batch stops when all have.
    """
    sets, _, width = basis.shape
    radius_column = (free[:, None] * valid)[..., None]
    regulariser = _REGULARISER * np.eye(2 * width + 1)
    moving = np.ones(sets, dtype=bool)
    for _ in range(_FIT_ITERATIONS):
        offset = xy - basis @ coef
        rho = np.maximum(np.sqrt(offset[..., 0] ** 2 + offset[..., 1] ** 2), 1e-9)
        residual = rho - radius[:, None]
        weight = np.minimum(1.0, _HUBER / np.maximum(np.abs(residual), 1e-12)) * valid
        unit = offset / rho[..., None]
        jac = np.concatenate((unit[..., :1] * basis, unit[..., 1:] * basis, radius_column), axis=2)  # -d r / d params
        jw = (jac * weight[..., None]).transpose(0, 2, 1)
        step = np.linalg.solve(jw @ jac + regulariser, jw @ residual[..., None])[..., 0] * moving[:, None]
        coef = coef + step[:, : 2 * width].reshape(sets, 2, width).transpose(0, 2, 1)
        radius = np.where(free, np.clip(radius + step[:, -1], *bounds), radius)
        moving &= np.abs(step).max(axis=1) >= _FIT_TOLERANCE
        if not moving.any():
            break
    return coef, radius


def _silhouette_radii(
    xy: FloatArray, axis: FloatArray, u: FloatArray, valid: FloatArray, eye_xy: FloatArray
) -> FloatArray:
    """Each set's stem radius from its points' spread across the line of sight; NaN with too few points.

    Depth pixels fall evenly across a stem's silhouette, so the lateral offsets from the axis are
    uniform in [-R, R] while depth noise acts along the line of sight, where it biases a radius fitted
    to the arc: R is the 90th percentile of |lateral| / 0.9, per slab of height and then the median
    over slabs (robust to another stem's points in a few slabs).
    """
    sets = u.shape[0]
    towards = eye_xy - axis
    towards /= np.maximum(np.sqrt(towards[..., :1] ** 2 + towards[..., 1:] ** 2), 1e-12)
    offset = xy - axis
    lateral = np.abs(offset[..., 0] * towards[..., 1] - offset[..., 1] * towards[..., 0]).ravel()
    # Slab of each point, numbered across the batch; padding goes to an extra slab per set, never used.
    slab_in_set = np.minimum(((u + 1.0) * 0.5 * _RADIUS_SLABS).astype(int), _RADIUS_SLABS - 1)
    slab = np.where(valid > 0, slab_in_set, _RADIUS_SLABS)
    slab = (slab + (_RADIUS_SLABS + 1) * np.arange(sets)[:, None]).ravel()
    order = np.lexsort((lateral, slab))  # by slab, then by |lateral| within it
    counts = np.bincount(slab, minlength=sets * (_RADIUS_SLABS + 1))
    starts = (np.cumsum(counts) - counts).reshape(sets, -1)[:, :-1]
    counts = counts.reshape(sets, -1)[:, :-1]
    used = counts >= _RADIUS_SLAB_POINTS
    rank = np.where(used, starts + (0.9 * (counts - 1)).astype(int), 0)
    ninetieth = np.sort(np.where(used, lateral[order[rank]], np.inf), axis=1)
    slabs = used.sum(axis=1)
    rows = np.arange(sets)
    median = 0.5 * (ninetieth[rows, np.maximum(slabs - 1, 0) // 2] + ninetieth[rows, slabs // 2])
    return np.where(slabs > 0, median / 0.9, np.nan)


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
        x, y, z = np.ascontiguousarray(remaining.T)
        lo, hi = np.quantile(z, (1 / 3, 2 / 3))
        low, high = np.flatnonzero(z <= lo), np.flatnonzero(z >= hi)
        if not len(low) or not len(high):
            break
        i = low[rng.integers(len(low), size=_RANSAC_HYPOTHESES)]
        j = high[rng.integers(len(high), size=_RANSAC_HYPOTHESES)]
        rise = np.maximum(z[j] - z[i], 1e-6)
        slope_x, slope_y = (x[j] - x[i]) / rise, (y[j] - y[i]) / rise
        dz = z[None, :] - z[i, None]  # (H, n)
        dx = x[None, :] - (x[i, None] + dz * slope_x[:, None])
        dy = y[None, :] - (y[i, None] + dz * slope_y[:, None])
        near = np.sqrt(dx * dx + dy * dy) <= _RANSAC_BAND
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

    A short piece extrapolates badly along its end tangent, so two pieces one above the other whose axes
    meet within `_JOIN_DISTANCE` are refitted as one tube, kept when that tube is thin. Meet: both carried
    on into the middle of the gap, or either carried on `_JOIN_DEPTH` into the other. Either, not both: a
    piece's end bent by a few stray points (where a peduncle leaves the stem) runs wild beyond it, while
    the other piece's axis, pinned by its whole length, goes on straight into it. Greedy, nearest gap first.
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
            into_above = above.z_range[0] + min(_JOIN_DEPTH, above.z_range[1] - above.z_range[0])
            into_below = below.z_range[1] - min(_JOIN_DEPTH, below.z_range[1] - below.z_range[0])
            in_gap = 0.5 * (above.z_range[0] + below.z_range[1])
            apart = min(
                float(np.linalg.norm(below.centre(z)[:2] - above.centre(z)[:2]))
                for z in (in_gap, into_above, into_below)
            )
            if apart <= _JOIN_DISTANCE:
                pairs.append((gap, i, j))
        for _, i, j in sorted(pairs):
            fit = _fit_tube(np.concatenate((members[i], members[j])), eye, limits)
            stem = fit.thin_stem(limits)
            if stem is not None:
                stems[i], members[i] = stem, fit.points
                del stems[j], members[j]
                joined = True
                break
    return stems, members


def _enclosing_tube(points: FloatArray, limits: StemLimits, thin_residual: float) -> ClusterFit:
    """The tube that holds all the points: around a vertical axis where that is thin enough, else around
    the points' straight line, else around their own curve; a rejection when even that is too thick.

    Such a cluster is no one thin stem (stems crossing, or the fruit of a truss the detector missed), and
    beyond its points a tube goes on along its end tangents: a curve's tangent fitted to a blob of fruit
    sweeps sideways through the neighbouring pick points' way out, while a vertical axis, as the plants
    hang, keeps such a tube to its column.
    """
    z0, z1 = float(points[:, 2].min()), float(points[:, 2].max())
    mid, half = 0.5 * (z0 + z1), 0.5 * (z1 - z0)
    curve = _DEGREE if z1 - z0 >= _SHORT_STEM else _SHORT_DEGREE
    for degree in (0, 1, curve):
        basis = np.vander((points[:, 2] - mid) / half, degree + 1, increasing=True)
        coef = np.linalg.lstsq(basis, points[:, :2], rcond=None)[0]
        offset = points[:, :2] - basis @ coef
        radius = float(np.sqrt(np.einsum("ij,ij->i", offset, offset)).max()) + limits.nominal_radius
        if radius <= limits.max_radius:
            x, y = _absolute_z(coef[:, 0], mid, half), _absolute_z(coef[:, 1], mid, half)
            return ClusterFit((StemCurve(x, y, (z0, z1), radius),), None, thin_residual)
    return ClusterFit((), f"{2000 * radius:.0f} mm thick, more than {2000 * limits.max_radius:.0f} mm", None)


def _absolute_z(
    coef_scaled: NDArray[np.floating[Any]], mid: float, half: float
) -> tuple[float, float, float, float, float]:
    """Coefficients of sum c_k ((z - mid) / half)^k as a quartic in absolute z (binomial expansion)."""
    coef = [0.0] * 5
    for k, c in enumerate(coef_scaled.tolist()):
        for j in range(k + 1):
            coef[j] += c * math.comb(k, j) * (-mid) ** (k - j) / half**k
    c0, c1, c2, c3, c4 = coef
    return c0, c1, c2, c3, c4
