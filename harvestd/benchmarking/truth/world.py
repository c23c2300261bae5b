"""The true obstacles and the robot's capsules among them: the stems, the ground, exact clearances.

A stem is its curve `x(z), y(z)` (the quartics of its `StemCurve`) over its z range, cut into chords
every `_CHORD` of height; each chord carries how far the curve strays from it (sampled finely), so
that a distance to the chord less that slack never overstates the distance to the curve. The robot
is the capsules of `docs/formats.md` (collision geometry): the gripper from the flange to the TCP,
the wrist and forearm between the origins of frames 5-6, 4-5 and 3-4, and, while held, the truss
hanging under the TCP. A capsule's clearance is its axis's distance to a stem's axis less both radii;
to the ground, its lowest axis point's height above it less its radius.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.benchmarking.truth.arm import ArmFrames, TruthArm
from harvestd.config import ToolConfig
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]

CAP = 0.15  # m: clearances above this are reported as this (nothing the truth decides depends on more)
_CHORD = 0.02  # m of height per chord
_COARSE = 0.2  # m of height per coarse chord (a lower bound that spares most fine chords)
_SLACK_SAMPLES = 8  # points per chord at which the curve's departure from it is measured
_RELEVANT = 1.6  # m: stems farther than this from the base's axis at every height cannot meet the arm


@dataclass(frozen=True)
class ToolShape:
    """The documented capsules of the tool and the held truss."""

    length: float
    radius: float
    link_radius: float
    truss_radius: float
    truss_top: float
    truss_bottom: float

    @classmethod
    def from_config(cls, tool: ToolConfig) -> ToolShape:
        return cls(tool.length, tool.radius, tool.link_radius, tool.truss_radius, tool.truss_top, tool.truss_bottom)


def stem_axis(stem: StemCurve, z: ArrayLike) -> FloatArray:
    """Axis points (n, 3) of a true stem at heights inside its range."""
    zs = np.asarray(z, dtype=float)
    x = np.polynomial.polynomial.polyval(zs, stem.coef_x)
    y = np.polynomial.polynomial.polyval(zs, stem.coef_y)
    return np.stack((x, y, zs), axis=-1)


def segment_distance(p1: FloatArray, q1: FloatArray, p2: FloatArray, q2: FloatArray) -> FloatArray:
    """Distance between segments p1-q1 and p2-q2, broadcast over leading axes (Lumelsky's clamped form)."""
    u, v, w = q1 - p1, q2 - p2, p1 - p2
    a = np.sum(u * u, axis=-1)
    b = np.sum(u * v, axis=-1)
    c = np.sum(v * v, axis=-1)
    d = np.sum(u * w, axis=-1)
    e = np.sum(v * w, axis=-1)
    denominator = a * c - b * b
    safe_a, safe_c = np.maximum(a, 1e-18), np.maximum(c, 1e-18)
    s = np.where(denominator > 1e-14 * np.maximum(a * c, 1e-18), (b * e - c * d) / np.maximum(denominator, 1e-30), 0.0)
    s = np.clip(s, 0.0, 1.0)
    t = (b * s + e) / safe_c
    # t outside [0, 1]: clamp it and recompute s for that end.
    s = np.where(t < 0.0, np.clip(-d / safe_a, 0.0, 1.0), np.where(t > 1.0, np.clip((b - d) / safe_a, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    gap = w + s[..., None] * u - t[..., None] * v
    return np.sqrt(np.sum(gap * gap, axis=-1))


class TruthWorld:
    """Clearances of the arm (and the held truss) to the true stems and the ground."""

    def __init__(self, arm: TruthArm, tool: ToolShape, stems: Sequence[StemCurve], ground_z: float) -> None:
        self.arm = arm
        self.tool = tool
        self.ground_z = float(ground_z)
        self.stems = tuple(stems)
        self._z0 = self.ground_z
        top = arm.d[0] + arm.reach_bound() + CAP
        per_coarse = round(_COARSE / _CHORD)
        coarse_count = max(1, math.ceil((top - self._z0) / _COARSE))
        count = coarse_count * per_coarse
        z = self._z0 + _CHORD * np.arange(count + 1)
        fine = np.linspace(0.0, 1.0, _SLACK_SAMPLES + 2)[1:-1]
        starts, ends, slack, radii = [], [], [], []
        for stem in self.stems:
            axis = stem_axis(stem, z)
            if np.min(np.hypot(axis[:, 0], axis[:, 1])) > _RELEVANT:
                continue
            inside = (z[:-1] >= stem.z_range[0] - 1e-9) & (z[1:] <= stem.z_range[1] + 1e-9)
            between = stem_axis(stem, (z[:-1, None] + _CHORD * fine).ravel()).reshape(count, -1, 3)
            stray = _stray(between, axis[:-1], axis[1:])
            starts.append(np.where(inside[:, None], axis[:-1], np.nan))
            ends.append(np.where(inside[:, None], axis[1:], np.nan))
            slack.append(1.5 * stray + 1e-6)
            radii.append(stem.radius)
        k = len(radii)
        self._starts = np.array(starts).reshape(k, count, 3)  # (K, C, 3); NaN outside the stem's range
        self._ends = np.array(ends).reshape(k, count, 3)
        self._slack = np.array(slack).reshape(k, count)
        self._radii = np.array(radii)
        # Coarse chords (every `_COARSE`) bound the fine ones from below: their slack covers the fine vertices'.
        vertices = np.concatenate((self._starts, self._ends[:, -1:]), axis=1)  # (K, C + 1, 3)
        c_start = vertices[:, :-1:per_coarse]
        c_end = vertices[:, per_coarse::per_coarse]
        inner = vertices[:, : count + 1][:, :count].reshape(k, coarse_count, per_coarse, 3)
        coarse_stray = _stray(inner, c_start, c_end)
        fine_slack = self._slack.reshape(k, coarse_count, per_coarse).max(axis=2)
        self._c_start = np.where(np.isnan(c_end), np.nan, c_start)
        self._c_end = np.where(np.isnan(c_start), np.nan, c_end)
        self._c_slack = np.where(np.isnan(coarse_stray), np.inf, coarse_stray) * 1.5 + fine_slack + 1e-6
        self._per_coarse = per_coarse
        self._reach = (
            CAP + max(tool.truss_radius, tool.link_radius, tool.radius) + (float(self._radii.max()) if k else 0.0)
        )
        longest = max(tool.truss_bottom - tool.truss_top, abs(arm.a[2]), abs(arm.a[3]), tool.length, abs(arm.d[4]))
        self._coarse_window = min(coarse_count, math.ceil((longest + 2 * self._reach) / _COARSE) + 1)
        self._fine_window = min(count, math.ceil((longest + 2 * self._reach) / _CHORD) + 1)

    def capsules(self, frames: ArmFrames, holding: bool) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Capsule axis ends (n, M, 3) and radii (M,): gripper, wrist 5-6, wrist 4-5, forearm 3-4[, truss]."""
        o = frames.origins
        t = self.tool
        a = [o[:, 6], o[:, 5], o[:, 4], o[:, 3]]
        b = [o[:, 7], o[:, 6], o[:, 5], o[:, 4]]
        radii = [t.radius, t.link_radius, t.link_radius, t.link_radius]
        if holding:
            down = np.array([0.0, 0.0, 1.0])
            a.append(o[:, 7] - t.truss_top * down)
            b.append(o[:, 7] - t.truss_bottom * down)
            radii.append(t.truss_radius)
        return np.stack(a, axis=1), np.stack(b, axis=1), np.array(radii)

    def clearance(self, q: ArrayLike, holding: bool | ArrayLike) -> FloatArray:
        """(n,) the smallest clearance of any capsule to a stem or the ground, capped at `CAP`."""
        return self.capsule_clearances(q, holding).min(axis=1)

    def capsule_clearances(self, q: ArrayLike, holding: bool | ArrayLike) -> FloatArray:
        """(n, 5) each capsule's clearance (the truss's +inf where not held), capped at `CAP`."""
        qs = np.asarray(q, dtype=float).reshape(-1, 6)
        held = np.broadcast_to(np.asarray(holding, dtype=bool), (len(qs),))
        a, b, radii = self.capsules(self.arm.frames(qs), True)
        ground = np.minimum(a[..., 2], b[..., 2]) - radii - self.ground_z
        result = np.minimum(np.minimum(ground, self._stem_clearance(a, b, radii)), CAP)
        result[~held, 4] = np.inf
        return result

    def _stem_clearance(self, a: FloatArray, b: FloatArray, radii: FloatArray) -> FloatArray:
        """(n, m) capsule clearances to the nearest stem: coarse chords first, fine ones where those come near."""
        n, m = a.shape[:2]
        k = len(self._radii)
        result = np.full((n, m), np.inf)
        if not k:
            return result
        low = np.minimum(a[..., 2], b[..., 2]) - self._reach - self._z0
        coarse_count = self._c_start.shape[1]
        first = np.clip(np.floor(low / _COARSE).astype(int), 0, coarse_count - self._coarse_window)
        index = first[..., None] + np.arange(self._coarse_window)  # (n, m, Wc)
        bound = segment_distance(
            a[None, ..., None, :], b[None, ..., None, :], self._c_start[:, index], self._c_end[:, index]
        )
        bound = bound - self._c_slack[:, index] - self._radii[:, None, None, None]
        bound = np.where(np.isnan(bound), np.inf, bound).min(axis=3) - radii  # (K, n, m)
        stem, row, capsule = np.nonzero(bound < CAP)
        if len(stem):
            fine_first = np.clip(
                np.floor(low[row, capsule] / _CHORD).astype(int), 0, self._starts.shape[1] - self._fine_window
            )
            fine = fine_first[:, None] + np.arange(self._fine_window)  # (P, Wf)
            distance = segment_distance(
                a[row, capsule][:, None],
                b[row, capsule][:, None],
                self._starts[stem[:, None], fine],
                self._ends[stem[:, None], fine],
            )
            surface = distance - self._slack[stem[:, None], fine]
            surface = np.where(np.isnan(surface), np.inf, surface).min(axis=1) - self._radii[stem] - radii[capsule]
            np.minimum.at(result, (row, capsule), surface)
        return result


def _stray(points: FloatArray, start: FloatArray, end: FloatArray) -> FloatArray:
    """How far points (..., P, 3) lie from their chords start-end (..., 3) at most: (...)."""
    chord = end - start
    length2 = np.maximum(np.sum(chord * chord, axis=-1), 1e-18)[..., None]
    t = np.clip(np.sum((points - start[..., None, :]) * chord[..., None, :], axis=-1) / length2, 0.0, 1.0)
    return np.linalg.norm(points - start[..., None, :] - t[..., None] * chord[..., None, :], axis=-1).max(axis=-1)
