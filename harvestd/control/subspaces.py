"""Sub-space division (eq. 4) and the swept-volume tests of the OPS filters (section 1.2).

Angles. The approach yaw `theta` is measured from the base's -y axis, counter-clockwise about +z;
the approach axis is `a(theta) = (sin theta, -cos theta, 0)` and the gripper's body lies behind its
tip, along `b(theta) = -a(theta)`. Seen from the pick point `P_d`, a stem whose axis crosses the
pick height at `P_h` is at bearing `phi = atan2(-(P_h - P_d)_x, (P_h - P_d)_y)`: the yaw at which
the gripper's body would point straight at it.

Eq. 4. The gripper is a capsule of radius `r_g` along `b(theta)` from `P_d`; a stem is a tube of
radius `r_s`. In the horizontal plane of the pick they touch exactly when the ray from `P_d` passes
within `r = r_s + r_g` of the stem's axis point (the Minkowski sum of the two discs), i.e. for
`|theta - phi_i| <= asin(r / l_i)`, `l_i = |P_h,i - P_d|` the horizontal distance. So `r` in eq. 4
is the stem radius plus the gripper radius, each stem blocks `phi_i ± asin(r_i / l_i)`, and the free
yaws within `planner.yaw_range_deg` between blocked intervals are the sub-spaces; with `k` stems
around the pick point there are up to `k + 1` of them (`k` all round). A stem nearer than `r` blocks
every yaw.

Sweeps. The filters test the volumes the gripper and the held truss sweep on straight moves (entry
along the approach axis; lift; withdrawal along `b(theta)` or any horizontal direction, the gripper
then sweeping a parallelogram) against the stem tubes with `StemSamples.strip_clearance` and
`sweep_clearance`, which never overstate a clearance. `fence` finds stems that close the truss in at
every height it can be lifted to.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.config import Config
from harvestd.control.collision import StemSamples, axis_points
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]
TAU = 2.0 * math.pi


def body_direction(theta: ArrayLike) -> FloatArray:
    """b(theta) = -a(theta), horizontal (..., 3): from the tool tip back along the gripper."""
    t = np.asarray(theta, dtype=float)
    return np.stack((-np.sin(t), np.cos(t), np.zeros_like(t)), axis=-1)


@dataclass(frozen=True)
class StemBearing:
    """A stem as seen from the pick point at its height (the P_h of eq. 4)."""

    stem: int
    point: tuple[float, float, float]  # P_h
    bearing: float  # phi, rad
    distance: float  # l, m
    half_width: float  # asin(r / l), rad; pi when the stem is nearer than r


@dataclass(frozen=True)
class Sector:
    """One sub-space: free yaws (lo, hi) between the blocked intervals of its bounding stems."""

    lo: float
    hi: float
    left_stem: int | None  # the stem bounding it at lo (None: the edge of the yaw range)
    right_stem: int | None

    @property
    def width(self) -> float:
        return self.hi - self.lo


def stem_bearings(stems: Sequence[StemCurve], pick: ArrayLike, gripper_radius: float) -> tuple[StemBearing, ...]:
    """Eq. 4's ingredients for every stem: P_h at the pick height, bearing, distance and blocked half-width."""
    p = np.asarray(pick, dtype=float)
    bearings = []
    for i, (s, h) in enumerate(zip(stems, axis_points(stems, p[2:3])[:, 0], strict=True)):
        v = h[:2] - p[:2]
        distance = float(math.hypot(v[0], v[1]))
        r = s.radius + gripper_radius
        half = math.pi if distance <= r else math.asin(r / distance)
        bearings.append(
            StemBearing(i, (float(h[0]), float(h[1]), float(h[2])), math.atan2(-v[0], v[1]), distance, half)
        )
    return tuple(bearings)


def divide(bearings: Sequence[StemBearing], yaw_range: tuple[float, float]) -> tuple[Sector, ...]:
    """The sub-spaces: yaws in `yaw_range` outside every stem's blocked interval, in increasing yaw."""
    lo_range, hi_range = yaw_range
    blocked: list[tuple[float, float, int]] = []
    for b in bearings:
        if b.half_width >= math.pi:
            return ()
        for shift in (-TAU, 0.0, TAU):
            lo, hi = b.bearing + shift - b.half_width, b.bearing + shift + b.half_width
            if hi > lo_range and lo < hi_range:
                blocked.append((lo, hi, b.stem))
    blocked.sort()
    sectors = []
    cursor, left = lo_range, None
    for lo, hi, stem in blocked:
        if lo > cursor:
            sectors.append(Sector(cursor, min(lo, hi_range), left, stem))
        if hi > cursor:
            cursor, left = hi, stem
    if cursor < hi_range:
        sectors.append(Sector(cursor, hi_range, left, None))
    sectors = [s for s in sectors if s.width > 1e-9]
    whole_turn = hi_range - lo_range >= TAU - 1e-9
    if whole_turn and len(sectors) > 1 and sectors[0].lo <= lo_range and sectors[-1].hi >= hi_range:
        # All round, the sectors at either end of the range are one, across +-pi.
        first, last = sectors[0], sectors.pop()
        sectors[0] = Sector(last.lo - TAU, first.hi, last.left_stem, first.right_stem)
    return tuple(sectors)


def yaw_samples(sector: Sector, step: float) -> FloatArray:
    """Yaws every `step` (on the grid of multiples of `step`) strictly inside the sector; its middle if none."""
    first = math.floor(sector.lo / step) + 1
    last = math.ceil(sector.hi / step) - 1
    grid: FloatArray = step * np.arange(first, last + 1, dtype=np.float64)
    return grid if len(grid) else np.array([0.5 * (sector.lo + sector.hi)])


@dataclass(frozen=True)
class SweepGeometry:
    """The moving parts and the clearances the filters demand of them."""

    tool_length: float
    gripper_radius: float
    truss_radius: float
    truss_top: float
    truss_bottom: float
    d1: float  # the tool tip's clearance at the entry waypoint
    d2: float  # the held truss's clearance on the way out
    gripper_clearance: float  # the gripper's clearance along its straight moves

    @classmethod
    def from_config(cls, config: Config) -> SweepGeometry:
        p, tool = config.planner, config.tool
        return cls(
            tool_length=tool.length,
            gripper_radius=tool.radius,
            truss_radius=tool.truss_radius,
            truss_top=tool.truss_top,
            truss_bottom=tool.truss_bottom,
            d1=p.d1,
            d2=p.d2,
            gripper_clearance=p.arm_clearance,
        )


def lift_heights(config: Config) -> tuple[float, ...]:
    """The lifts W_C tries, least first: 0, `lift_step`, 2 `lift_step`, ... up to `max_lift` (0 alone if no step)."""
    p = config.planner
    lifts = np.arange(0.0, p.max_lift + 1e-9, p.lift_step) if p.lift_step > 0 else np.zeros(1)
    return tuple(round(float(h), 9) for h in lifts)


@dataclass(frozen=True)
class ExitCheck:
    """Per yaw sample: the least lift with a free way out (NaN if none) and the clearances found."""

    lift: FloatArray  # (n,)
    truss_clearance: FloatArray  # (n,) best over the lifts tried, m
    gripper_margin: FloatArray  # (n,) the gripper's clearance less what it must keep, best over the lifts
    # where the truss was clear (-inf where it never was): what blocked those, m
    required: float  # what the truss had to keep: min(d2, half its clearance as it hangs at the cut)
    start_clearance: float  # the truss under the pick point, before it moves


class Sweeps:
    """Swept-volume tests around one pick point (vectorised over yaw samples)."""

    def __init__(self, stems: Sequence[StemCurve], pick: ArrayLike, geometry: SweepGeometry, lifts: ArrayLike) -> None:
        self.pick = np.asarray(pick, dtype=float)
        self.g = geometry
        self.lifts = np.asarray(lifts, dtype=float)
        reach = max(geometry.truss_radius, geometry.gripper_radius) + max(geometry.d1, geometry.d2) + 0.02
        z = self.pick[2]
        self.samples = StemSamples(stems, z - geometry.truss_bottom - reach, z + float(self.lifts.max()) + reach)

    def entry_clearance(self, theta: ArrayLike, distance: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Per yaw (n,): the gripper surface's clearance over its straight way in from the entry waypoint
        `distance` back along the approach axis to the pick pose, and the tool tip's at the entry waypoint."""
        g, p = self.g, self.pick
        b = body_direction(theta)[..., :2]
        entry = p[:2] + np.asarray(distance, dtype=float)[..., None] * b
        sweep = self.samples.strip_clearance(p[:2], entry + g.tool_length * b, p[2], p[2]) - g.gripper_radius
        tip = self.samples.strip_clearance(entry, entry, p[2], p[2]) - g.gripper_radius
        return sweep, tip

    def truss_start_clearance(self) -> float:
        g, p = self.g, self.pick
        return float(self.samples.strip_clearance(p[:2], p[:2], p[2] - g.truss_bottom, p[2] - g.truss_top)) - (
            g.truss_radius
        )

    def exits(
        self, theta: ArrayLike, distance: ArrayLike, direction: ArrayLike | None = None, lifts: ArrayLike | None = None
    ) -> ExitCheck:
        """W_C per yaw: lift the truss by the least of `lifts` (by default those W_C tries) that frees it, then
        carry it `distance` out horizontally along `direction` (n, 2), unit (b(theta), back along the approach
        axis, by default), the gripper keeping its yaw.

        The truss must keep `min(d2, c0 / 2)` from every stem surface, c0 being its clearance as it hangs
        at the cut: where it hangs nearer than 2 d2 to a stem it may use up half of that gap on its way
        out (it cannot keep a clearance it does not have). The gripper keeps `gripper_clearance`, or
        its clearance at the pick pose if less.
        """
        g, p = self.g, self.pick
        thetas = np.atleast_1d(np.asarray(theta, dtype=float))
        b = body_direction(thetas)[:, :2]  # (n, 2)
        out_direction = b if direction is None else np.broadcast_to(np.asarray(direction, dtype=float), b.shape)
        withdraw = np.broadcast_to(np.asarray(distance, dtype=float), thetas.shape)[:, None]
        start = self.truss_start_clearance()
        required, gripper_required = self._required(b, start)
        lift = np.full(len(thetas), np.nan)
        best = np.full(len(thetas), -np.inf)
        margin = np.full(len(thetas), -np.inf)
        if start <= 0.0:
            return ExitCheck(lift, np.full(len(thetas), start), margin, required, start)
        for h in self.lifts if lifts is None else np.atleast_1d(np.asarray(lifts, dtype=float)):
            open_ = np.isnan(lift)
            if not open_.any():
                break
            top = p + np.array([0.0, 0.0, h])
            bb, out, way = b[open_], withdraw[open_], out_direction[open_]
            truss_up, gripper_up = self._lift_clearances(bb, h)
            truss_out = self.samples.strip_clearance(
                top[:2], top[:2] + out * way, top[2] - g.truss_bottom, top[2] - g.truss_top
            )
            gripper_out = self.samples.sweep_clearance(top[:2], top[:2] + g.tool_length * bb, out * way, top[2], top[2])
            truss = np.minimum(truss_up, truss_out - g.truss_radius)
            gripper = np.minimum(gripper_up, gripper_out - g.gripper_radius)
            truss_clear = truss >= required
            gripper_short = gripper - gripper_required[open_]
            index = np.flatnonzero(open_)
            best[index] = np.maximum(best[index], truss)
            margin[index[truss_clear]] = np.maximum(margin[index[truss_clear]], gripper_short[truss_clear])
            lift[index[truss_clear & (gripper_short >= 0.0)]] = h
        return ExitCheck(lift, best, margin, required, start)

    def free_lifts(self, theta: float) -> FloatArray:
        """The lifts of `lifts` (ascending) straight up from the pick pose at yaw `theta` that keep the truss
        and the gripper as clear as `exits` asks, up to the first that does not: the ways out a sampled
        route may start from."""
        b = body_direction(np.array([theta]))[:, :2]
        start = self.truss_start_clearance()
        required, gripper_required = self._required(b, start)
        free = []
        for h in np.sort(self.lifts[self.lifts > 0.0]):
            truss, gripper = self._lift_clearances(b, float(h))
            if start <= 0.0 or truss[0] < required or gripper[0] < gripper_required[0]:
                break
            free.append(h)
        return np.array(free)

    def _required(self, b: FloatArray, start: float) -> tuple[float, FloatArray]:
        """What the truss (hanging `start` from the stems) and the gripper (per approach direction b (n, 2))
        must keep on the way out: see `exits`."""
        g, p = self.g, self.pick
        at_pick = self.samples.strip_clearance(p[:2], p[:2] + g.tool_length * b, p[2], p[2]) - g.gripper_radius
        return min(g.d2, 0.5 * start), np.minimum(g.gripper_clearance, at_pick)

    def _lift_clearances(self, b: FloatArray, h: float) -> tuple[FloatArray, FloatArray]:
        """Per approach direction b (n, 2): the truss's and the gripper's surface clearance as the gripper
        lifts the truss straight up by h from the pick pose."""
        g, p = self.g, self.pick
        top = p + np.array([0.0, 0.0, h])
        truss = self.samples.strip_clearance(p[:2], p[:2], p[2] - g.truss_bottom, top[2] - g.truss_top)
        gripper = self.samples.strip_clearance(top[:2], top[:2] + g.tool_length * b, p[2], top[2])
        return np.broadcast_to(truss - g.truss_radius, (len(b),)), gripper - g.gripper_radius


def fence(
    stems: Sequence[StemCurve], pick: ArrayLike, truss_radius: float, heights: ArrayLike, outside: float
) -> tuple[int, ...] | None:
    """Stems of the model that fence the held truss in: a closed chain of them, each neighbour's axis
    less than `2 truss_radius` plus both radii from the next at every one of `heights` (the heights the
    truss's top can reach), winding around the pick point and not around the base's axis, every edge
    more than `outside` from it (where a way out ends). No way out exists then: between two such stems
    the truss touches one. None when no chain of up to `_FENCE_CHAIN` stems does."""
    p = np.asarray(pick, dtype=float)
    z = np.asarray(heights, dtype=float)
    axes = axis_points(stems, z)[..., :2]  # (K, Z, 2)
    near = [i for i in range(len(stems)) if np.hypot(*(axes[i, 0] - p[:2])) <= _FENCE_NEAR]
    if len(near) < 3:
        return None
    xy = axes[near]
    radii = np.array([stems[i].radius for i in near])
    gap = np.linalg.norm(xy[:, None] - xy[None], axis=-1) - radii[:, None, None] - radii[None, :, None]
    closed = np.all(gap < 2.0 * truss_radius, axis=-1)
    np.fill_diagonal(closed, False)
    for chain in _chains(closed):
        polygon = xy[list(chain)]  # (L, Z, 2)
        if _winding(polygon[:, 0], p[:2]) == 0 or _edge_distance(polygon) <= outside:
            continue
        if any(_winding(polygon[:, k], np.zeros(2)) != 0 for k in range(polygon.shape[1])):
            continue
        return tuple(near[i] for i in chain)
    return None


_FENCE_NEAR = 0.3  # m: stems this near the pick point (at its height) may fence the truss in
_FENCE_CHAIN = 8


def _chains(adjacent: NDArray[np.bool_]) -> Iterator[tuple[int, ...]]:
    """Simple cycles of the graph, each once, shortest first, up to `_FENCE_CHAIN` vertices."""

    def of_length(path: list[int], length: int) -> Iterator[tuple[int, ...]]:
        if len(path) == length:
            if adjacent[path[-1], path[0]] and path[1] < path[-1]:
                yield tuple(path)
            return
        for nxt in np.flatnonzero(adjacent[path[-1]]):
            if nxt > path[0] and nxt not in path:
                yield from of_length([*path, int(nxt)], length)

    for length in range(3, min(len(adjacent), _FENCE_CHAIN) + 1):
        for first in range(len(adjacent)):
            yield from itertools.islice(of_length([first], length), 2000)


def _winding(polygon: FloatArray, point: FloatArray) -> int:
    v = polygon - point
    angles = np.arctan2(v[:, 1], v[:, 0])
    turns = (np.diff(np.concatenate((angles, angles[:1]))) + math.pi) % TAU - math.pi
    return round(float(turns.sum()) / TAU)


def _edge_distance(polygons: FloatArray) -> float:
    """The least distance from the base's axis to the edges of the polygons (L, Z, 2)."""
    a, b = polygons, np.roll(polygons, -1, axis=0)
    d = b - a
    t = np.clip(-np.sum(a * d, axis=-1) / np.maximum(np.sum(d * d, axis=-1), 1e-18), 0.0, 1.0)
    return float(np.linalg.norm(a + t[..., None] * d, axis=-1).min())
