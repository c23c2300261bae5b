"""The arm as the truth sees it: the documented modified-DH chain, its frames and a numeric inverse.

Link i is `RotX(alpha(i-1)) TransX(a(i-1)) RotZ(q_i + offset_i) TransZ(d_i)`; the TCP lies
`tool_length` along the flange's z axis. The inverse is Levenberg-Marquardt from many seeds at once:
slower and less complete than a closed form, but it shares no assumption with the planner's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from harvestd.config import Config

FloatArray = NDArray[np.float64]

# The published table (`docs/formats.md`, the arm model): d1, d2, a2, a3, d5, d6 per model, metres.
LENGTHS = {
    "aubo_i3": (0.157, 0.119, 0.266, 0.2565, 0.1025, 0.094),
    "aubo_i5": (0.122, 0.1215, 0.408, 0.376, 0.1025, 0.094),
    "aubo_i10": (0.1632, 0.2013, 0.647, 0.6005, 0.1025, 0.094),
    "aubo_i12": (0.163, 0.191, 0.580, 0.5525, 0.1175, 0.1035),
    "aubo_i16": (0.163, 0.191, 0.480, 0.370, 0.1175, 0.1035),
}
ALPHA = (0.0, -math.pi / 2, math.pi, math.pi, -math.pi / 2, math.pi / 2)
OFFSET = (math.pi, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0)

_DAMPING = (0.1, 0.01, 1e-4, 1e-7)  # LM damping, each for a quarter of the iterations
_ITERATIONS = 60
_MAX_STEP = 0.4  # rad per iteration in any joint
_SOLVED = 1e-8  # m and rad: a pose error below this is a solution
_SAME = 1e-4  # rad: solutions closer than this in every joint are one


def horizontal_rotation(theta: ArrayLike, y_up: ArrayLike) -> FloatArray:
    """Tool rotations (..., 3, 3) with z = (sin theta, -cos theta, 0) and y straight down (or up)."""
    t = np.asarray(theta, dtype=float)
    up = np.broadcast_to(np.asarray(y_up, dtype=bool), t.shape)
    z = np.stack((np.sin(t), -np.cos(t), np.zeros_like(t)), axis=-1)
    y = np.zeros_like(z)
    y[..., 2] = np.where(up, 1.0, -1.0)
    x = np.cross(y, z)
    return np.stack((x, y, z), axis=-1)


@dataclass(frozen=True)
class ArmFrames:
    """Frame origins 0-6 and the TCP (n, 8, 3), joint axes z_1..z_6 (n, 6, 3), tool rotation (n, 3, 3)."""

    origins: FloatArray
    axes: FloatArray
    tool: FloatArray

    @property
    def tcp(self) -> FloatArray:
        return self.origins[:, 7]


@dataclass(frozen=True)
class TruthArm:
    a: tuple[float, ...]  # a(i-1)
    d: tuple[float, ...]
    lower: FloatArray
    upper: FloatArray
    tool_length: float

    @classmethod
    def from_config(cls, config: Config) -> TruthArm:
        d1, d2, a2, a3, d5, d6 = LENGTHS[config.arm.model]
        return cls(
            a=(0.0, 0.0, a2, a3, 0.0, 0.0),
            d=(d1, d2, 0.0, 0.0, d5, d6),
            lower=np.radians(config.arm.joint_lower_limit_deg),
            upper=np.radians(config.arm.joint_upper_limit_deg),
            tool_length=config.tool.length,
        )

    def frames(self, q: ArrayLike) -> ArmFrames:
        qs = np.asarray(q, dtype=float).reshape(-1, 6)
        n = len(qs)
        R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        p = np.zeros((n, 3))
        origins = np.zeros((n, 8, 3))
        axes = np.zeros((n, 6, 3))
        for i in range(6):
            ca, sa = math.cos(ALPHA[i]), math.sin(ALPHA[i])
            rx = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
            theta = qs[:, i] + OFFSET[i]
            c, s = np.cos(theta), np.sin(theta)
            rz = np.zeros((n, 3, 3))
            rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
            p = p + self.a[i] * R[:, :, 0]
            R = (R @ rx) @ rz
            p = p + self.d[i] * R[:, :, 2]
            origins[:, i + 1] = p
            axes[:, i] = R[:, :, 2]
        origins[:, 7] = p + self.tool_length * R[:, :, 2]
        return ArmFrames(origins, axes, R)

    def within_limits(self, q: ArrayLike) -> NDArray[np.bool_]:
        qs = np.asarray(q, dtype=float).reshape(-1, 6)
        return np.all((qs >= self.lower) & (qs <= self.upper), axis=1)

    def solve(self, rotation: ArrayLike, position: ArrayLike, seeds: ArrayLike) -> list[FloatArray]:
        """Per target pose (m, 3, 3) and (m, 3): the distinct solutions within the joint limits that the
        seeds (s, 6) converge to, as (k, 6) arrays."""
        R_goal = np.asarray(rotation, dtype=float).reshape(-1, 3, 3)
        p_goal = np.asarray(position, dtype=float).reshape(-1, 3)
        start = np.asarray(seeds, dtype=float).reshape(-1, 6)
        m, s = len(p_goal), len(start)
        q, solved = self.follow(np.repeat(R_goal, s, axis=0), np.repeat(p_goal, s, axis=0), np.tile(start, (m, 1)))
        result = []
        for i in range(m):
            found = q[i * s : (i + 1) * s][solved[i * s : (i + 1) * s]]
            distinct: list[FloatArray] = []
            for candidate in found:
                if all(np.abs(candidate - other).max() > _SAME for other in distinct):
                    distinct.append(candidate)
            result.append(np.array(distinct).reshape(-1, 6))
        return result

    def follow(
        self, rotation: ArrayLike, position: ArrayLike, seeds: ArrayLike, iterations: int = _ITERATIONS
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """One solution per pose (n, 3, 3), (n, 3) from its own seed (n, 6), wrapped to [-pi, pi), and
        whether it converged within the joint limits."""
        R_goal = np.asarray(rotation, dtype=float).reshape(-1, 3, 3)
        p_goal = np.asarray(position, dtype=float).reshape(-1, 3)
        q = np.asarray(seeds, dtype=float).reshape(-1, 6).copy()
        for k in range(iterations):
            damping = _DAMPING[min(len(_DAMPING) - 1, k * len(_DAMPING) // iterations)]
            error, J = self._error_and_jacobian(q, R_goal, p_goal)
            A = J @ np.swapaxes(J, 1, 2) + damping * np.eye(6)
            step = np.einsum("nji,nj->ni", J, np.linalg.solve(A, error[..., None])[..., 0])
            step *= np.minimum(1.0, _MAX_STEP / np.maximum(np.abs(step).max(axis=1, keepdims=True), 1e-12))
            q = q + step
        error, _ = self._error_and_jacobian(q, R_goal, p_goal)
        q = (q + math.pi) % (2.0 * math.pi) - math.pi
        return q, (np.abs(error).max(axis=1) < _SOLVED) & self.within_limits(q)

    def _error_and_jacobian(
        self, q: FloatArray, R_goal: FloatArray, p_goal: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        f = self.frames(q)
        position_error = p_goal - f.tcp
        rotation_error = Rotation.from_matrix(R_goal @ np.swapaxes(f.tool, 1, 2)).as_rotvec()
        lever = f.tcp[:, None, :] - f.origins[:, 1:7]
        J = np.concatenate((np.cross(f.axes, lever), f.axes), axis=2)  # (n, joint, 6): columns
        return np.concatenate((position_error, rotation_error), axis=1), np.swapaxes(J, 1, 2)

    def lever_arms(self, holding_extra: float) -> FloatArray:
        """Per joint, a bound on the distance from its axis to any point of the capsules' axes: the links
        after it (|a| + |d| each), the tool and `holding_extra` (how far the truss hangs below the TCP)."""
        link = np.abs(np.array(self.a)) + np.abs(np.array(self.d))
        after = np.array([link[i + 1 :].sum() for i in range(6)])
        return after + self.tool_length + holding_extra

    def reach_bound(self) -> float:
        """A bound on the TCP's distance from the origin of frame 1 (triangle inequality along the chain)."""
        return float(sum(abs(x) for x in self.a[1:]) + sum(abs(x) for x in self.d[1:]) + self.tool_length)
