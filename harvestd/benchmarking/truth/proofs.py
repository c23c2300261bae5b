"""Proofs that no pick exists: the pick point out of the arm's reach, or the truss caged by the stems.

Out of reach. Frames 2-5 of the chain lie in the arm's plane, `d2` from the base's axis, with
`|O5 - O2| <= a2 + a3 + d5`; at a pick pose O5 lies `tool_length + d6` behind the TCP along the
horizontal approach axis. So a pick point P is reachable only if
`(|P_xy| - tool_length - d6)_+^2 + (P_z - d1)^2 <= (a2 + a3 + d5)^2 + d2^2`, whatever the yaw.

Caged. Follow one point of the held truss's axis, at `truss_top` below the TCP, where the truss is a
disc of radius `r_t` at every height. A closed chain of stems in which each two neighbours' axes lie
less than `2 r_t + r_i + r_j` apart at every height that point can reach is a fence it cannot cross:
between two such stems the disc touches one of them. If the chain winds around the point where the
truss hangs and neither winds around nor comes near the place by the base where a way out must end,
the point would have to cross it, so no way out exists. The heights are checked every `_STEP`, with
what the stems can move in between (their slopes) taken off the gaps.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.benchmarking.truth.arm import TruthArm
from harvestd.benchmarking.truth.world import ToolShape, stem_axis
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]

_STEP = 0.01  # m between the heights at which a fence is checked
_NEAR = 0.35  # m: stems this near the pick point (horizontally, at its height) may fence the truss in
_LONGEST_CHAIN = 8
_MOST_CHAINS = 20000


def out_of_reach(arm: TruthArm, pick: ArrayLike) -> str | None:
    """Why no horizontal pick pose at `pick` can be reached, or None if this bound cannot tell."""
    p = np.asarray(pick, dtype=float)
    d1, d2, a2, a3, d5, d6 = arm.d[0], arm.d[1], arm.a[2], arm.a[3], arm.d[4], arm.d[5]
    horizontal = max(0.0, math.hypot(p[0], p[1]) - arm.tool_length - d6)
    needed = math.sqrt(horizontal**2 + (p[2] - d1) ** 2 - d2**2) if horizontal**2 + (p[2] - d1) ** 2 > d2**2 else 0.0
    if needed <= a2 + a3 + d5:
        return None
    return (
        f"out of reach: a horizontal pick pose there puts the wrist {needed * 1000:.0f} mm from the shoulder, "
        f"the arm spans {(a2 + a3 + d5) * 1000:.0f} mm"
    )


def caged(
    stems: Sequence[StemCurve],
    pick: ArrayLike,
    tool: ToolShape,
    arm: TruthArm,
    ground_z: float,
    clear_radius: float,
    clear_heights: tuple[float, float],
) -> str | None:
    """Why the held truss cannot leave the stems around `pick` for where a way out ends (the TCP within
    `clear_radius` of the base's axis, between `clear_heights`), or None if no fence of stems proves it."""
    p = np.asarray(pick, dtype=float)
    z_lo = ground_z + tool.truss_bottom - tool.truss_top
    z_hi = arm.d[0] + arm.reach_bound() - tool.truss_top
    heights = np.arange(z_lo, z_hi + _STEP, _STEP)
    start_height = p[2] - tool.truss_top
    near = []
    for i, stem in enumerate(stems):
        if stem.z_range[0] > z_lo or stem.z_range[1] < z_hi:
            continue
        at_pick = stem_axis(stem, [start_height])[0]
        if math.hypot(at_pick[0] - p[0], at_pick[1] - p[1]) <= _NEAR:
            near.append(i)
    if len(near) < 3:
        return None
    axes = np.stack([stem_axis(stems[i], heights)[:, :2] for i in near])  # (K, Z, 2)
    slope = np.linalg.norm(np.diff(axes, axis=1), axis=2).max(axis=1) / _STEP  # (K,) horizontal m per m of height
    radii = np.array([stems[i].radius for i in near])
    fence = np.zeros((len(near), len(near)), dtype=bool)
    widest = np.zeros_like(fence, dtype=float)
    for i, j in itertools.combinations(range(len(near)), 2):
        gap = np.linalg.norm(axes[i] - axes[j], axis=1) + 0.5 * _STEP * (slope[i] + slope[j]) - radii[i] - radii[j]
        fence[i, j] = fence[j, i] = bool(np.all(gap < 2.0 * tool.truss_radius))
        widest[i, j] = widest[j, i] = float(gap.max())
    start = np.array([stem_axis(stems[i], [start_height])[0, :2] for i in near])
    lo, hi = clear_heights[0] - tool.truss_top, clear_heights[1] - tool.truss_top
    goal_heights = np.flatnonzero((heights >= lo - _STEP) & (heights <= hi + _STEP))
    for chain in _cycles(fence):
        polygon_start = start[list(chain)]
        if _winding(polygon_start, p[:2]) == 0:
            continue
        polygons = axes[list(chain)][:, goal_heights]  # (L, Z', 2)
        if _nearest_edge_to_origin(polygons) <= clear_radius:
            continue
        if any(_winding(polygons[:, k], np.zeros(2)) != 0 for k in range(polygons.shape[1])):
            continue
        names = "-".join(str(near[i]) for i in chain)
        gap = max(widest[a, b] for a, b in zip(chain, (*chain[1:], chain[0]), strict=True))
        return (
            f"caged: stems {names} leave gaps of at most {gap * 1000:.0f} mm between their surfaces around the "
            f"truss (it needs {2000 * tool.truss_radius:.0f} mm) at every height from {z_lo:.2f} to {z_hi:.2f} m"
        )
    return None


def _cycles(adjacent: NDArray[np.bool_]) -> Iterator[tuple[int, ...]]:
    """Simple cycles of the graph, each once, shortest first, up to `_LONGEST_CHAIN` vertices and
    `_MOST_CHAINS` in all."""
    n = len(adjacent)
    drawn = 0

    def of_length(path: list[int], length: int) -> Iterator[tuple[int, ...]]:
        if len(path) == length:
            if adjacent[path[-1], path[0]] and path[1] < path[-1]:
                yield tuple(path)
            return
        for nxt in np.flatnonzero(adjacent[path[-1]]):
            if nxt > path[0] and nxt not in path:
                yield from of_length([*path, int(nxt)], length)

    for length in range(3, min(n, _LONGEST_CHAIN) + 1):
        for first in range(n):
            for cycle in of_length([first], length):
                drawn += 1
                if drawn > _MOST_CHAINS:
                    return
                yield cycle


def _winding(polygon: FloatArray, point: FloatArray) -> int:
    """The winding number of the closed polygon (L, 2) around `point`."""
    v = polygon - point
    angles = np.arctan2(v[:, 1], v[:, 0])
    turns = np.diff(np.concatenate((angles, angles[:1])))
    turns = (turns + math.pi) % (2.0 * math.pi) - math.pi
    return round(float(turns.sum()) / (2.0 * math.pi))


def _nearest_edge_to_origin(polygons: FloatArray) -> float:
    """The least distance from the base's axis to the polygons' edges (L, Z, 2) at any height."""
    a = polygons
    b = np.roll(polygons, -1, axis=0)
    d = b - a
    t = np.clip(-np.sum(a * d, axis=-1) / np.maximum(np.sum(d * d, axis=-1), 1e-18), 0.0, 1.0)
    return float(np.linalg.norm(a + t[..., None] * d, axis=-1).min())
