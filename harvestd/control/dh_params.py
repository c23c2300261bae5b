"""The modified-DH table of an AUBO i-series arm: the published one per model, or the controller's
calibrated one (`getKinematicsParam`), and how far that strays from the exact structure the closed-form
inverse kinematics assumes (joints 2-4 parallel)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

# alpha(i-1) and theta offsets of every i-series arm; only the lengths differ between models.
NOMINAL_ALPHA = (0.0, -math.pi / 2, math.pi, math.pi, -math.pi / 2, math.pi / 2)
NOMINAL_THETA_OFFSET = (math.pi, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0)

# Published lengths (m): d1, d2, a2, a3, d5, d6.
MODEL_LENGTHS: dict[str, tuple[float, float, float, float, float, float]] = {
    "aubo_i3": (0.157, 0.119, 0.266, 0.2565, 0.1025, 0.094),
    "aubo_i5": (0.122, 0.1215, 0.408, 0.376, 0.1025, 0.094),
    "aubo_i10": (0.1632, 0.2013, 0.647, 0.6005, 0.1025, 0.094),
    "aubo_i12": (0.163, 0.191, 0.580, 0.5525, 0.1175, 0.1035),
    "aubo_i16": (0.163, 0.191, 0.480, 0.370, 0.1175, 0.1035),
}

# A calibrated table may deviate from the exact structure by this much and still seed from the closed form.
MAX_ANGLE_DEVIATION = 0.05  # rad
MAX_LENGTH_DEVIATION = 0.01  # m


def _six_floats(values: Any, what: str) -> tuple[float, ...]:
    if (
        isinstance(values, str | bytes)
        or not hasattr(values, "__len__")
        or len(values) != 6
        or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in values)
    ):
        raise ValueError(f"{what}: expected 6 finite numbers, got {values!r}")
    return tuple(float(v) for v in values)


def _angle_deviation(angle: float, nominal: float) -> float:
    return abs((angle - nominal + math.pi) % math.tau - math.pi)


@dataclass(frozen=True)
class DHParams:
    """Modified (Craig) DH table, one entry per joint in the documented table's row order (index 0 = joint 1).

    `alpha[k]` and `a[k]` are that row's `alpha(i-1)` and `a(i-1)`; `beta[k]` tilts the joint's axis about
    the intermediate y axis (the calibration of parallel axes), applied after `a[k]`.
    """

    alpha: tuple[float, ...]
    a: tuple[float, ...]
    d: tuple[float, ...]
    theta_offset: tuple[float, ...]
    beta: tuple[float, ...] = (0.0,) * 6

    def __post_init__(self) -> None:
        for name in ("alpha", "a", "d", "theta_offset", "beta"):
            object.__setattr__(self, name, _six_floats(getattr(self, name), f"DHParams.{name}"))

    @classmethod
    def for_model(cls, name: str) -> DHParams:
        """The published table of an i-series model (`aubo_i3`, `aubo_i5`, `aubo_i10`, `aubo_i12`, `aubo_i16`)."""
        try:
            d1, d2, a2, a3, d5, d6 = MODEL_LENGTHS[name]
        except KeyError:
            raise ValueError(f"unknown arm model {name!r}; expected one of {', '.join(MODEL_LENGTHS)}") from None
        return cls(
            alpha=NOMINAL_ALPHA,
            a=(0.0, 0.0, a2, a3, 0.0, 0.0),
            d=(d1, d2, 0.0, 0.0, d5, d6),
            theta_offset=NOMINAL_THETA_OFFSET,
        )

    @classmethod
    def from_controller(cls, params: Mapping[str, Any]) -> DHParams:
        """The reply of `getKinematicsParam`: `{"a", "alpha", "d", "theta", "beta"}`, six values each.

        `theta` holds the joint offsets; `beta` (parallel-axis tilt about y) may be absent, meaning zero.
        """
        if not isinstance(params, Mapping):
            raise ValueError(f"getKinematicsParam: expected an object, got {params!r}")
        columns: dict[str, tuple[float, ...]] = {}
        for key in ("a", "alpha", "d", "theta", "beta"):
            if key not in params:
                if key == "beta":
                    columns[key] = (0.0,) * 6
                    continue
                raise ValueError(f"getKinematicsParam: missing {key!r}")
            columns[key] = _six_floats(params[key], f"getKinematicsParam: {key}")
        return cls(
            alpha=columns["alpha"], a=columns["a"], d=columns["d"], theta_offset=columns["theta"], beta=columns["beta"]
        )

    def structure_deviation(self) -> tuple[float, float]:
        """Largest departure (rad, m) from the exact i-series structure that the closed form assumes."""
        angles = [_angle_deviation(x, n) for x, n in zip(self.alpha, NOMINAL_ALPHA, strict=True)]
        angles += [_angle_deviation(x, n) for x, n in zip(self.theta_offset, NOMINAL_THETA_OFFSET, strict=True)]
        angles += [abs(b) for b in self.beta]
        lengths = [abs(self.a[i]) for i in (0, 1, 4, 5)]
        return max(angles), max(lengths)

    def closed_form_lengths(self) -> tuple[float, float, float, float, float, float]:
        """`d1, d2, a2, a3, d5, d6` of the nearest exact table.

        `d3` and `d4` only shift the arm plane along the parallel axes (z3 = -z2, z4 = z2), so they fold
        exactly into the plane's offset `d2 - d3 + d4`.
        """
        a, d = self.a, self.d
        return d[0], d[1] - d[2] + d[3], a[2], a[3], d[4], d[5]
