"""The robot's own body, which no target may lie in: the base column (a vertical cylinder about the
J1 axis, from the floor up to the shoulder) and the cart under the arm, whose top is the mounting plane
(z = 0), above the floor (`planner.floor_z`). Points are judged here; the planners' free space does
not know the body yet."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from harvestd.control.dh_params import MODEL_LENGTHS

if TYPE_CHECKING:
    from harvestd.config import Config


class BodyPart(StrEnum):
    BASE = "the arm's base column"
    CART = "the cart under the arm (below its mounting plane)"
    FLOOR = "the floor"


@dataclass(frozen=True)
class RobotBody:
    base_radius: float  # m, about the base's z axis
    base_top: float  # m: the shoulder's height (d1)
    cart_min: tuple[float, float, float]
    cart_max: tuple[float, float, float]  # its z: the mounting plane
    floor_z: float

    @classmethod
    def from_config(cls, config: Config) -> RobotBody:
        p = config.planner
        lo, hi = p.cart_min, p.cart_max
        shoulder = MODEL_LENGTHS[config.arm.model][0]  # d1
        return cls(p.base_radius, shoulder, (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2]), p.floor_z)

    def part_at(self, point: ArrayLike, margin: float) -> BodyPart | None:
        """The part of the body (grown by `margin`) a point lies in, None if it is clear of them all."""
        x, y, z = (float(v) for v in np.asarray(point, dtype=float).reshape(3))
        if z < self.floor_z + margin:
            return BodyPart.FLOOR
        if math.hypot(x, y) < self.base_radius + margin and z < self.base_top + margin:
            return BodyPart.BASE
        lo, hi = self.cart_min, self.cart_max
        inside = all(a - margin <= v <= b + margin for v, a, b in zip((x, y, z), lo, hi, strict=True))
        return BodyPart.CART if inside else None
