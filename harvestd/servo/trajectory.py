"""The joint stream the servo loop takes: 6-joint samples every `dt` with their phase labels."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class StreamTrajectory:
    """A joint stream sampled every `dt` with a phase label per sample (the plan file's `trajectory`).

    Velocities and accelerations come from the clamped cubic spline through the samples: its constant
    jerk between samples lets the limiter pass an in-limit stream unchanged (central differences do not).
    """

    q: FloatArray  # (n, 6)
    qd: FloatArray
    qdd: FloatArray
    phase: tuple[str, ...]
    dt: float

    @classmethod
    def from_samples(cls, q: ArrayLike, phase: Sequence[str] | None = None, dt: float = 0.008) -> StreamTrajectory:
        positions = np.array(q, dtype=float)
        if positions.ndim != 2 or positions.shape[1] != 6 or len(positions) < 1:
            raise ValueError(f"a trajectory is a list of 6-joint samples, got shape {positions.shape}")
        if not np.isfinite(positions).all():
            raise ValueError("a trajectory sample is not finite")
        labels = tuple(phase) if phase is not None else ("",) * len(positions)
        if len(labels) != len(positions):
            raise ValueError(f"{len(labels)} phase labels for {len(positions)} samples")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"trajectory dt must be positive, got {dt}")
        velocities, accelerations = _spline_derivatives(positions, dt)
        for array in (positions, velocities, accelerations):
            array.flags.writeable = False
        return cls(positions, velocities, accelerations, labels, float(dt))

    @classmethod
    def from_plan(cls, trajectory: Mapping[str, Any]) -> StreamTrajectory:
        """From the `trajectory` object of a plan file: `{"dt": 0.008, "q": [[...], ...], "phase": [...]}`."""
        return cls.from_samples(trajectory["q"], trajectory.get("phase"), float(trajectory.get("dt", 0.008)))

    def __len__(self) -> int:
        return len(self.q)

    @property
    def duration_s(self) -> float:
        return len(self.q) * self.dt


def _spline_derivatives(q: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    if len(q) < 2:
        return np.zeros_like(q), np.zeros_like(q)
    spline = CubicSpline(np.arange(len(q)) * dt, q, bc_type="clamped")
    t = np.arange(len(q)) * dt
    return spline(t, 1), spline(t, 2)
