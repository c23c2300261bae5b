"""Collision geometry: stems as tubes around their curves, the robot as capsules, exact distances.

One implementation serves the OPS planner, the task-priority controller, the OMPL baselines and the
benchmark's checks, so every part agrees on what "touching a stem" means.

Stems. A `StemCurve` is a smooth, near-vertical space curve that goes on along its end tangents
beyond its fitted z range (the stems hang from the wire to the ground). `StemObstacles` samples each
curved part every 5 mm (every 4th sample is a coarse vertex) and keeps the two straight end chords
(20 m along the end tangents: exact, since the curve is straight there). A query takes the coarse
vertex nearest the segment, then the exact closest points between the segment and the 5 mm chords
within one coarse step either side of it, and the two end chords. Where the distance along the
curve is convex in z (exactly so for a straight stem) the minimiser lies in that window; a chord of
length h departs from a curve of curvature k by k h^2 / 8, so the result is the curve's exact
distance to within ~3 um for stems bending with radii >= 1 m (tested against dense sampling).

Signed distance of a capsule (segment a-b, radius rc) to a stem (radius rs):
`distance(segment, stem axis) - rc - rs`, negative when they overlap.

Robot. `RobotCapsules` places the capsules of `docs/formats.md` from the DH frames of
`ArmKinematics.frame_poses(q)`: the gripper (`tool.radius`, flange to TCP), the wrist and forearm
(`tool.link_radius`, between the origins of DH frames 3-4, 4-5, 5-6) and, while held, the truss: a
vertical capsule (`tool.truss_radius`) from `truss_top` to `truss_bottom` below the TCP.

Everything is vectorised over leading axes: many capsules, many configurations, all stems at once.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.config import ToolConfig
from harvestd.vision.stems import StemCurve

if TYPE_CHECKING:
    from harvestd.control.kinematics import ArmKinematics

FloatArray = NDArray[np.float64]

_EXTENSION = 20.0  # m: the straight end chords, longer than any workspace
_TINY = 1e-18


def closest_points_segments(
    p1: FloatArray, q1: FloatArray, p2: FloatArray, q2: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Closest points of segments p1-q1 and p2-q2 and their distance, broadcasting over leading axes.

    Either segment may be a point. Returns (distance (...), point on the first (..., 3), point on the second).
    The classic clamped solution (Ericson, Real-Time Collision Detection, 5.1.9), branch-free.
    """
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    b = np.einsum("...i,...i->...", d1, d2)
    c = np.einsum("...i,...i->...", d1, r)
    f = np.einsum("...i,...i->...", d2, r)
    a_ok, e_ok = a > _TINY, e > _TINY
    safe_a, safe_e = np.where(a_ok, a, 1.0), np.where(e_ok, e, 1.0)
    denom = a * e - b * b
    parallel = denom <= 1e-12 * np.maximum(a * e, _TINY)
    s = np.where(parallel, 0.0, np.clip((b * f - c * e) / np.where(parallel, 1.0, denom), 0.0, 1.0))
    s = np.where(a_ok, s, 0.0)
    t = np.where(e_ok, (b * s + f) / safe_e, 0.0)
    s = np.where(t < 0.0, np.clip(-c / safe_a, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / safe_a, 0.0, 1.0), s))
    s = np.where(a_ok, s, 0.0)
    t = np.clip(t, 0.0, 1.0)
    on1 = p1 + s[..., None] * d1
    on2 = p2 + t[..., None] * d2
    diff = on1 - on2
    return np.sqrt(np.einsum("...i,...i->...", diff, diff)), on1, on2


def axis_points(stems: Sequence[StemCurve], z: ArrayLike) -> FloatArray:
    """`StemCurve.centre` of every stem at heights `z` (n,) at once: (K, n, 3), by Horner's rule.

    Beyond a stem's fitted range its axis goes on along the end tangent, as in `StemCurve`.
    """
    heights = np.asarray(z, dtype=float).reshape(-1)
    if not stems:
        return np.zeros((0, len(heights), 3))
    coef = np.array([(s.coef_x, s.coef_y) for s in stems])  # (K, 2, 5)
    lo = np.array([s.z_range[0] for s in stems])[:, None]
    hi = np.array([s.z_range[1] for s in stems])[:, None]
    inside = np.clip(heights[None, :], lo, hi)  # (K, n)
    value = np.broadcast_to(coef[:, :, 4:5], (len(stems), 2, len(heights))).copy()
    slope = np.zeros_like(value)
    for k in range(3, -1, -1):
        slope = slope * inside[:, None, :] + value
        value = value * inside[:, None, :] + coef[:, :, k : k + 1]
    xy = value + (heights[None, :] - inside)[:, None, :] * slope
    return np.concatenate((xy.transpose(0, 2, 1), np.broadcast_to(heights, inside.shape)[..., None]), axis=-1)


@dataclass(frozen=True)
class SegmentStemDistances:
    """Per query segment and stem: axis distance, closest points and the stem's z there."""

    distance: FloatArray  # (..., K) segment to stem axis, >= 0
    segment_point: FloatArray  # (..., K, 3)
    stem_point: FloatArray  # (..., K, 3) on the axis
    tangent: FloatArray  # (..., K, 3) unit, up: the direction of the 5 mm chord the stem point lies on


@dataclass(frozen=True)
class NearestStemPoint:
    """The axis point of the nearest stem to a query point (the paper's p_ob) and that stem's tangent there."""

    stem: int
    point: FloatArray  # (3,)
    tangent: FloatArray  # (3,) unit, pointing up
    axis_distance: float  # query point to the axis
    clearance: float  # axis_distance - stem radius


class StemObstacles:
    """Stem tubes prepared for distance queries. Immutable after construction.

    Per stem: the curved part (its fitted z range) as vertices every `fine_step` (every
    `FINE_PER_COARSE`-th of them is a coarse vertex), and the two straight end chords along the end
    tangents. A query takes the nearest coarse vertex, then the exact closest points on the fine chords
    within one coarse step either side of it (for a distance convex in z, as for a straight stem, the
    minimiser lies there) and on the two end chords.
    """

    FINE_PER_COARSE = 4

    def __init__(self, stems: Sequence[StemCurve], fine_step: float = 0.005) -> None:
        self.stems: tuple[StemCurve, ...] = tuple(stems)
        self.fine_step = fine_step
        self.radii = np.array([s.radius for s in self.stems], dtype=float)
        f = self.FINE_PER_COARSE
        coarse_counts = [max(2, int(np.ceil((s.z_range[1] - s.z_range[0]) / (f * fine_step))) + 1) for s in self.stems]
        longest = max(coarse_counts, default=2)
        k, fine_count = len(self.stems), f * (longest - 1) + 1
        heights = np.zeros((k, fine_count + 4))
        for i, (stem, n) in enumerate(zip(self.stems, coarse_counts, strict=True)):
            z0, z1 = stem.z_range
            z = np.linspace(z0, z1, f * (n - 1) + 1)
            # Pad with the top vertex: repeated vertices make zero-length chords that never win over a neighbour.
            heights[i] = np.concatenate(
                (z, np.full(fine_count - len(z), z1), [z0 - _EXTENSION, z0, z1, z1 + _EXTENSION])
            )
        # Every stem at every stem's heights in one evaluation; each keeps its own.
        points = axis_points(self.stems, heights.reshape(-1)).reshape(k, k, fine_count + 4, 3)[
            np.arange(k), np.arange(k)
        ]
        self._fine = points[:, :fine_count].copy()
        self._ends = points[:, fine_count:].reshape(k, 2, 2, 3).copy()  # stem, (below, above), (start, end)
        self._coarse = self._fine[:, ::f]  # (K, C, 3)
        self._window = np.arange(-f, f)  # fine chords [j-f, j+f) around fine vertex j
        # All chords (fine ones, then the two end chords) as start points and vectors, for point queries.
        starts = np.concatenate((self._fine[:, :-1], self._ends[:, :, 0]), axis=1)
        vectors = np.concatenate((np.diff(self._fine, axis=1), self._ends[:, :, 1] - self._ends[:, :, 0]), axis=1)
        self._chord_start, self._chord_vector = starts, vectors
        self._chord_length2 = np.maximum(np.einsum("kci,kci->kc", vectors, vectors), _TINY)
        self._hull_start, self._hull_end, self._hull_slack = self._hull(self.BOUND_PIECES)

    BOUND_PIECES = 4  # chords of each curved part in the bound of `capsule_clearance`

    def _hull(self, pieces: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """A coarse stand-in for each stem: `pieces` chords over its curved part and the two end chords,
        with how far (K,) the 5 mm chords stray from it at most. Distances to the stand-in, less that,
        bound the distances to the model from below: a point on a 5 mm chord lies between two fine
        vertices, and the distance to a segment is convex, so it strays no more than they do."""
        count = self._fine.shape[1]
        cuts = np.unique(np.round(np.linspace(0, count - 1, pieces + 1)).astype(int))
        piece = np.clip(np.searchsorted(cuts, np.arange(count), side="right") - 1, 0, len(cuts) - 2)
        start = self._fine[:, cuts[piece]]  # (K, n, 3): each fine vertex's piece
        vector = self._fine[:, cuts[piece + 1]] - start
        rel = self._fine - start
        t = np.clip(
            np.einsum("kni,kni->kn", rel, vector) / np.maximum(np.einsum("kni,kni->kn", vector, vector), _TINY),
            0.0,
            1.0,
        )
        slack = np.linalg.norm(rel - t[..., None] * vector, axis=-1).max(axis=1, initial=0.0)
        starts = np.concatenate((self._fine[:, cuts[:-1]], self._ends[:, :, 0]), axis=1)  # (K, P + 2, 3)
        ends = np.concatenate((self._fine[:, cuts[1:]], self._ends[:, :, 1]), axis=1)
        return starts, ends, slack + 1e-6  # rounding

    def capsule_clearance_bound(self, a: ArrayLike, b: ArrayLike, radius: ArrayLike) -> FloatArray:
        """A lower bound (...) of `capsule_clearance`, from the coarse stand-ins (`_hull`): a few times
        cheaper, and within the stand-ins' slack (about a millimetre for these near-straight stems)."""
        a = np.asarray(a, dtype=float)[..., None, None, :]
        b = np.asarray(b, dtype=float)[..., None, None, :]
        if not len(self.stems):
            return np.full(np.broadcast_shapes(a.shape, b.shape)[:-3], np.inf)
        distance, _, _ = closest_points_segments(a, b, self._hull_start, self._hull_end)  # (..., K, P + 2)
        surface = distance.min(axis=-1) - self._hull_slack - self.radii  # (..., K)
        bound: FloatArray = surface.min(axis=-1) - np.asarray(radius, dtype=float)
        return bound

    def __len__(self) -> int:
        return len(self.stems)

    def segment_distances(self, a: ArrayLike, b: ArrayLike) -> SegmentStemDistances:
        """Distances from segments a-b (..., 3) to every stem axis (a == b: a point)."""
        a = np.asarray(a, dtype=float)
        b = np.asarray(b, dtype=float)
        shape = np.broadcast_shapes(a.shape, b.shape)[:-1]
        k = len(self.stems)
        if k == 0:
            empty = np.zeros((*shape, 0, 3))
            return SegmentStemDistances(np.full((*shape, 0), np.inf), empty, empty, empty)
        a = np.broadcast_to(a, (*shape, 3))[..., None, None, :]  # (..., 1, 1, 3)
        b = np.broadcast_to(b, (*shape, 3))[..., None, None, :]

        # Coarse: the nearest coarse vertex of each stem's curved part.
        d = b - a
        dd = np.maximum(np.einsum("...i,...i->...", d, d), _TINY)
        rel = self._coarse - a  # (..., K, C, 3)
        t = np.clip(np.einsum("...i,...i->...", rel, d) / dd, 0.0, 1.0)
        gap = rel - t[..., None] * d
        nearest = np.argmin(np.einsum("...i,...i->...", gap, gap), axis=-1)  # (..., K)

        # Fine: exact closest points on the chords around it, and on the two straight end chords.
        f = self.FINE_PER_COARSE
        last = self._fine.shape[1] - 1
        first = np.clip(nearest[..., None] * f + self._window, 0, last - 1)  # (..., K, 2f)
        stem_index = np.arange(k)[:, None]
        p2 = self._fine[stem_index, first]  # (..., K, 2f, 3)
        q2 = self._fine[stem_index, first + 1]
        p2 = np.concatenate((p2, np.broadcast_to(self._ends[:, :, 0], (*p2.shape[:-2], 2, 3))), axis=-2)
        q2 = np.concatenate((q2, np.broadcast_to(self._ends[:, :, 1], (*q2.shape[:-2], 2, 3))), axis=-2)
        dist, on_segment, on_stem = closest_points_segments(a, b, p2, q2)  # (..., K, 2f+2)
        best = np.argmin(dist, axis=-1)[..., None]
        chord = np.take_along_axis(q2 - p2, best[..., None], axis=-2)[..., 0, :]
        return SegmentStemDistances(
            distance=np.take_along_axis(dist, best, axis=-1)[..., 0],
            segment_point=np.take_along_axis(on_segment, best[..., None], axis=-2)[..., 0, :],
            stem_point=np.take_along_axis(on_stem, best[..., None], axis=-2)[..., 0, :],
            tangent=chord / np.linalg.norm(chord, axis=-1, keepdims=True),
        )

    def capsule_clearance(
        self, a: ArrayLike, b: ArrayLike, radius: ArrayLike, exact_below: float = np.inf
    ) -> FloatArray:
        """Signed distance (...) of capsules a-b with `radius` (broadcast to (...)) to the nearest stem tube.

        +inf when there are no stems. With `exact_below`, capsules whose lower bound
        (`capsule_clearance_bound`) is already at least that get the bound instead: every value below
        `exact_below` is exact, every other one is at least `exact_below` (so comparisons with a
        threshold up to it are exact), and far capsules cost a fraction of the exact query.
        """
        if not len(self.stems):
            return np.full(np.broadcast_shapes(np.shape(a), np.shape(b))[:-1], np.inf)
        if np.isinf(exact_below):
            d = self.segment_distances(a, b).distance  # (..., K)
            exact: FloatArray = np.min(d - self.radii - np.asarray(radius, dtype=float)[..., None], axis=-1)
            return exact
        shape = np.broadcast_shapes(np.shape(a), np.shape(b))
        a = np.broadcast_to(np.asarray(a, dtype=float), shape).reshape(-1, 3)
        b = np.broadcast_to(np.asarray(b, dtype=float), shape).reshape(-1, 3)
        r = np.broadcast_to(np.asarray(radius, dtype=float), shape[:-1]).reshape(-1)
        result = self.capsule_clearance_bound(a, b, r)
        near = np.flatnonzero(result < exact_below)
        if len(near):
            result[near] = self.capsule_clearance(a[near], b[near], r[near])
        return result.reshape(shape[:-1])

    def nearest_stem_point(self, point: ArrayLike) -> NearestStemPoint | None:
        """The nearest stem's axis point to `point` (3,), None when there are no stems.

        The same coarse-to-fine search as `segment_distances`, specialised to a point (the controller
        asks this every tick): the nearest coarse vertex, then the exact feet on the fine chords around
        it and on the end chords.
        """
        if not len(self.stems):
            return None
        p = np.asarray(point, dtype=float)
        f = self.FINE_PER_COARSE
        k = np.arange(len(self.stems))[:, None]
        rel = self._coarse - p
        nearest = np.argmin(np.einsum("kci,kci->kc", rel, rel), axis=1)
        fine_chords = self._fine.shape[1] - 1
        window = np.clip(nearest[:, None] * f + self._window, 0, fine_chords - 1)
        chords = np.concatenate((window, np.broadcast_to([fine_chords, fine_chords + 1], (len(self.stems), 2))), axis=1)
        start, vector = self._chord_start[k, chords], self._chord_vector[k, chords]  # (K, 2f + 2, 3)
        t = np.clip(np.einsum("kci,kci->kc", p - start, vector) / self._chord_length2[k, chords], 0.0, 1.0)
        feet = start + t[..., None] * vector
        gap = p - feet
        distance2 = np.einsum("kci,kci->kc", gap, gap)
        best = np.argmin(distance2, axis=1)
        rows = np.arange(len(self.stems))
        distance = np.sqrt(distance2[rows, best])
        tangent = vector[rows, best]
        tangent = tangent / np.linalg.norm(tangent, axis=1, keepdims=True)
        return self.nearest_of(
            SegmentStemDistances(distance, np.broadcast_to(p, feet[:, 0].shape), feet[rows, best], tangent)
        )

    def nearest_of(self, result: SegmentStemDistances) -> NearestStemPoint:
        """The nearest stem (by surface) of one query's distances, with its axis point and tangent there."""
        clearance = result.distance - self.radii
        i = int(np.argmin(clearance))
        return NearestStemPoint(
            stem=i,
            point=result.stem_point[i],
            tangent=result.tangent[i],
            axis_distance=float(result.distance[i]),
            clearance=float(clearance[i]),
        )


class StemSamples:
    """Stem axes sampled densely over a z window, for volumes swept by vertical segments (a held truss).

    A vertical segment [z_lo, z_hi] moving horizontally from `start` to `end` sweeps a vertical strip;
    a capsule of radius R sweeps the strip grown by R, which is free when the strip's distance to every
    stem surface is at least R. `strip_clearance` gives that distance from the axis samples, minus half
    the 3-D spacing of consecutive samples (between two samples the curve is nearer by at most that),
    so it never overstates the clearance and understates it by at most one sample spacing.
    """

    def __init__(self, stems: Sequence[StemCurve], z_lo: float, z_hi: float, step: float = 0.004) -> None:
        self.stems = tuple(stems)
        self.z = np.arange(z_lo, z_hi + step, step)
        axes = axis_points(self.stems, self.z)
        self.xy = axes[..., :2]  # (K, Z, 2)
        spacing = np.linalg.norm(np.diff(axes, axis=1), axis=-1).max(axis=1) if len(self.z) > 1 else np.zeros(len(axes))
        self.radii = np.array([s.radius for s in self.stems], dtype=float)
        self._margin = 0.5 * spacing  # (K,)

    def strip_clearance(
        self, start: ArrayLike, end: ArrayLike, z_lo: float, z_hi: float, horizon: float = 0.15
    ) -> FloatArray:
        """Distance (...) from the strips over the horizontal segments start-end (..., 2), all between heights
        z_lo and z_hi, to the nearest stem surface; +inf with no stems.

        Only stem samples within `horizon` of the heights are looked at: the axis distance is exact below
        `horizon` and reported as `horizon` above it (a stem further away in z is at least that far).
        """
        levels = (self.z >= z_lo - horizon) & (self.z <= z_hi + horizon)
        xy, z = self.xy[:, levels], self.z[levels]
        p = np.asarray(start, dtype=float)[..., None, None, :]  # (..., 1, 1, 2)
        d = np.asarray(end, dtype=float)[..., None, None, :] - p
        rel = xy - p  # (..., K, Z, 2)
        dd = np.maximum(d[..., 0] ** 2 + d[..., 1] ** 2, _TINY)
        t = np.clip((rel[..., 0] * d[..., 0] + rel[..., 1] * d[..., 1]) / dd, 0.0, 1.0)
        gx, gy = rel[..., 0] - t * d[..., 0], rel[..., 1] - t * d[..., 1]
        vertical = np.maximum(0.0, np.maximum(z_lo - z, z - z_hi))
        axis = np.sqrt(gx * gx + gy * gy + vertical * vertical).min(axis=-1, initial=horizon)  # (..., K)
        distance = np.minimum(axis, horizon) - self.radii - self._margin
        return distance.min(axis=-1) if distance.shape[-1] else np.full(distance.shape[:-1], np.inf)

    def sweep_clearance(
        self, start: ArrayLike, end: ArrayLike, shift: ArrayLike, z_lo: float, z_hi: float, horizon: float = 0.15
    ) -> FloatArray:
        """`strip_clearance` of the parallelogram the horizontal segment start-end (..., 2) sweeps when it is
        moved by `shift` (..., 2): a gripper carried sideways. Where the shift runs along the segment it is
        the strip over their union."""
        levels = (self.z >= z_lo - horizon) & (self.z <= z_hi + horizon)
        xy, z = self.xy[:, levels], self.z[levels]
        a = np.asarray(start, dtype=float)
        u = np.asarray(end, dtype=float) - a
        v = np.broadcast_to(np.asarray(shift, dtype=float), np.broadcast_shapes(a.shape, u.shape))
        a, u = np.broadcast_to(a, v.shape), np.broadcast_to(u, v.shape)
        corners = (a, a + u, a + u + v, a + v)
        rel = xy - a[..., None, None, :]  # (..., K, Z, 2)
        det = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
        flat = np.abs(det) <= 1e-12 * np.maximum(np.sum(u * u, axis=-1) * np.sum(v * v, axis=-1), _TINY)
        safe = np.where(flat, 1.0, det)[..., None, None]
        s = (rel[..., 0] * v[..., None, None, 1] - rel[..., 1] * v[..., None, None, 0]) / safe
        t = (u[..., None, None, 0] * rel[..., 1] - u[..., None, None, 1] * rel[..., 0]) / safe
        inside = ~flat[..., None, None] & (s >= 0.0) & (s <= 1.0) & (t >= 0.0) & (t <= 1.0)
        planar = np.full(rel.shape[:-1], np.inf)
        for p, q in zip(corners, (*corners[1:], corners[0]), strict=True):
            d = q - p
            dd = np.maximum(np.sum(d * d, axis=-1), _TINY)[..., None, None]
            r = xy - p[..., None, None, :]
            f = np.clip((r[..., 0] * d[..., None, None, 0] + r[..., 1] * d[..., None, None, 1]) / dd, 0.0, 1.0)
            planar = np.minimum(
                planar, np.hypot(r[..., 0] - f * d[..., None, None, 0], r[..., 1] - f * d[..., None, None, 1])
            )
        planar = np.where(inside, 0.0, planar)
        vertical = np.maximum(0.0, np.maximum(z_lo - z, z - z_hi))
        axis = np.sqrt(planar * planar + vertical * vertical).min(axis=-1, initial=horizon)
        distance = np.minimum(axis, horizon) - self.radii - self._margin
        return distance.min(axis=-1) if distance.shape[-1] else np.full(distance.shape[:-1], np.inf)


@dataclass(frozen=True)
class RobotCapsules:
    """The robot's collision capsules (`[tool]` in config.toml), placed from DH frame poses."""

    tool_length: float
    gripper_radius: float
    link_radius: float
    truss_radius: float
    truss_top: float
    truss_bottom: float

    NAMES = ("gripper", "wrist 5-6", "wrist 4-5", "forearm 3-4", "truss")

    @classmethod
    def from_tool_config(cls, tool: ToolConfig) -> RobotCapsules:
        return cls(tool.length, tool.radius, tool.link_radius, tool.truss_radius, tool.truss_top, tool.truss_bottom)

    def radii(self, holding_truss: bool) -> FloatArray:
        r = [self.gripper_radius, self.link_radius, self.link_radius, self.link_radius]
        return np.array([*r, self.truss_radius] if holding_truss else r)

    def segments(self, frames: ArrayLike, holding_truss: bool) -> tuple[FloatArray, FloatArray]:
        """Capsule end points (..., M, 3) from DH frame poses (..., 7, 4, 4); M = 5 with the truss, else 4."""
        T = np.asarray(frames, dtype=float)
        origin = T[..., :, :3, 3]  # (..., 7, 3)
        flange = origin[..., 6, :]
        tcp = flange + self.tool_length * T[..., 6, :3, 2]
        starts = [flange, origin[..., 5, :], origin[..., 4, :], origin[..., 3, :]]
        ends = [tcp, flange, origin[..., 5, :], origin[..., 4, :]]
        if holding_truss:
            down = np.array([0.0, 0.0, 1.0])
            starts.append(tcp - self.truss_top * down)
            ends.append(tcp - self.truss_bottom * down)
        return np.stack(starts, axis=-2), np.stack(ends, axis=-2)

    def floor_clearances(self, frames: ArrayLike, holding_truss: bool, floor_z: float) -> FloatArray:
        """Height (..., M) of every capsule's surface above the floor at `floor_z`."""
        a, b = self.segments(frames, holding_truss)
        return np.minimum(a[..., 2], b[..., 2]) - self.radii(holding_truss) - floor_z

    def clearances(
        self, frames: ArrayLike, obstacles: StemObstacles, holding_truss: bool, exact_below: float = np.inf
    ) -> FloatArray:
        """Signed distance (..., M) of every capsule to the nearest stem (`exact_below`: as in
        `StemObstacles.capsule_clearance`)."""
        a, b = self.segments(frames, holding_truss)
        return obstacles.capsule_clearance(a, b, self.radii(holding_truss), exact_below)


def clearance(
    kinematics: ArmKinematics,
    q: ArrayLike,
    obstacles: StemObstacles,
    capsules: RobotCapsules,
    holding_truss: bool | ArrayLike,
    exact_below: float = np.inf,
    floor_z: float | None = None,
) -> FloatArray:
    """Smallest signed distance (n,) of the robot (and the truss where held) to the stems (and, with
    `floor_z`, the floor), per configuration.

    `holding_truss` is one flag for all configurations or one per configuration; `exact_below` as in
    `StemObstacles.capsule_clearance`.
    """
    frames = kinematics.frame_poses_batch(np.asarray(q, dtype=float).reshape(-1, 6))
    held = np.broadcast_to(np.asarray(holding_truss, dtype=bool), (len(frames),))
    per_capsule = capsules.clearances(frames, obstacles, holding_truss=True, exact_below=exact_below)  # (n, 5)
    if floor_z is not None:
        per_capsule = np.minimum(per_capsule, capsules.floor_clearances(frames, True, floor_z))
    per_capsule[~held, -1] = np.inf
    return per_capsule.min(axis=-1) if len(frames) else np.zeros(0)
