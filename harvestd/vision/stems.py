"""The stem model: each stem a space curve x(z), y(z) of quartic polynomials (the paper's eq. 3).

Coefficients are in absolute base-frame z (`x = a0 + a1 z + ... + a4 z^4`), as the plan file carries
them. A fit is only trusted over its `z_range`; the stems hang from a wire ~2 m up to the ground, so
beyond that range a stem is taken to go on along its end tangent rather than along the quartic,
which diverges. The simulated greenhouse uses the same type for its ground truth (fitted over the
stem's whole length), so planner, checks and truth share one geometry.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, SupportsFloat

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class StemCurve:
    coef_x: tuple[float, float, float, float, float]
    coef_y: tuple[float, float, float, float, float]
    z_range: tuple[float, float]
    radius: float

    def centre(self, z: ArrayLike) -> FloatArray:
        """Points on the stem's axis at heights `z`: shape (3,) for a scalar, (n, 3) for n heights."""
        zs = np.asarray(z, dtype=float)
        if zs.ndim == 0:  # plain floats: a scalar height costs a few microseconds, not a dozen array calls
            h = float(zs)
            inside = min(max(h, self.z_range[0]), self.z_range[1])
            x = _polyval(self.coef_x, inside) + (h - inside) * _polyder(self.coef_x, inside)
            y = _polyval(self.coef_y, inside) + (h - inside) * _polyder(self.coef_y, inside)
            return np.array([x, y, h])
        inside = np.clip(zs, *self.z_range)
        x = _polyval(self.coef_x, inside) + (zs - inside) * _polyder(self.coef_x, inside)
        y = _polyval(self.coef_y, inside) + (zs - inside) * _polyder(self.coef_y, inside)
        return np.stack([x, y, zs], axis=-1)

    def tangent(self, z: ArrayLike) -> FloatArray:
        """Unit tangents (pointing up) at heights `z`, shaped like `centre`."""
        zs = np.asarray(z, dtype=float)
        inside = np.clip(np.atleast_1d(zs), *self.z_range)
        d = np.stack([_polyder(self.coef_x, inside), _polyder(self.coef_y, inside), np.ones_like(inside)], axis=-1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return d[0] if zs.ndim == 0 else d

    def to_json(self) -> dict[str, Any]:
        """The plan file's form (`docs/formats.md`), radius included."""
        return {
            "coef_x": list(self.coef_x),
            "coef_y": list(self.coef_y),
            "z_range": list(self.z_range),
            "radius": self.radius,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any], default_radius: float = 0.008) -> StemCurve:
        return cls(
            coef_x=quartic(data["coef_x"]),
            coef_y=quartic(data["coef_y"]),
            z_range=(float(data["z_range"][0]), float(data["z_range"][1])),
            radius=float(data.get("radius", default_radius)),
        )


def quartic(coef: Iterable[SupportsFloat]) -> tuple[float, float, float, float, float]:
    """Five coefficients a0..a4 as the plain floats a `StemCurve` holds."""
    a0, a1, a2, a3, a4 = (float(c) for c in coef)
    return a0, a1, a2, a3, a4


def _polyval(coef: tuple[float, ...], z: Any) -> Any:
    """sum c_k z^k for a float or an array, by Horner's rule like `numpy.polynomial.polynomial.polyval`."""
    value = coef[-1]
    for c in coef[-2::-1]:
        value = c + value * z
    return value


def _polyder(coef: tuple[float, ...], z: Any) -> Any:
    return _polyval(tuple(k * c for k, c in enumerate(coef))[1:], z)
