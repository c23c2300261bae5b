"""AUBO i-series kinematics: a Pinocchio model of the modified-DH chain and its closed-form inverse.

The chain (`docs/formats.md`) is Craig's modified DH, link `i` being
`RotX(alpha[i]) TransX(a[i]) RotY(beta[i]) RotZ(q[i] + theta_offset[i]) TransZ(d[i])`, where
`alpha[i]`, `a[i]` are the table's `alpha(i-1)`, `a(i-1)`. `beta` is the parallel-axis calibration
angle (Hayati) of the controller's `getKinematicsParam`; it is zero on the published tables. Each
link's fixed part is the placement of a revolute-z joint, so Pinocchio's joint frame `i` is DH frame
`i` and the model gives FK and Jacobians directly. The TCP is DH frame 6 (the flange) moved
`tool_length` along its z axis.

Inverse kinematics is closed-form because joints 2, 3, 4 are parallel: the wrist point `p5`
(where the axes of joints 5 and 6 meet, `d6` behind the flange) lies in the arm plane, which sits at
distance `d2` from the J1 axis, giving two `q1`; the angle between the flange z axis and the arm-plane
normal gives two `q5`; `q6` follows from the flange x, y axes; and a planar 2-link problem gives two
elbows for `q2, q3`, `q4` closing the orientation. The up to 8 branches are computed together as
numpy arrays; every representation `q +- 2 pi` within the limits is a separate solution.

Singular poses give valid solutions, never NaN: at the shoulder singularity (`p5` in the plane of
axes 1 and 2, at distance `d2` from the J1 axis) the two `q1` merge, at the stretched or folded elbow
(`q3 = 0` or `pi`) the two elbows merge, and merged branches are returned once. At the wrist
singularity (`sin q5 = 0`, joint 6 parallel to joints 2-4) there is a continuum: `q6` only swings the
wrist origin around `p5`, and the others follow. One representative is returned, with `q6` as near
`q_ref[5]` (or 0) as the elbow's reach allows. `q5` comes from atan2, not acos, so it stays exact
next to that singularity; every solution's FK matches the pose to about 1e-15.

With calibrated parameters (`getKinematicsParam(real=true)`) the exact assumptions break by
fractions of a millimetre: the closed form on the nearest exact table seeds a damped Newton
(Levenberg-Marquardt) refinement on the calibrated model, so `ik` stays exact (to 1e-12) on either
kind of table. There the solutions within about a degree of a singularity, where the nominal and
calibrated branches differ most, may be missed.

An `ArmKinematics` holds one Pinocchio `Data` buffer: use one instance per thread.
"""

from __future__ import annotations

import itertools
import math
from typing import TYPE_CHECKING, Literal

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import lapack

from harvestd.control.dh_params import MAX_ANGLE_DEVIATION, MAX_LENGTH_DEVIATION, DHParams
from harvestd.control.transforms import homogeneous, orientation_error, rot_x, rot_y, rot_z

if TYPE_CHECKING:
    from harvestd.config import Config

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


_EXACT = 1e-12  # deviations below this keep the closed form exact
# Reach tolerance on the sine/cosine arguments: a pose outside by ~1e-10 m (rounding) is clamped onto the boundary.
_REACH_TOLERANCE = 1e-9
# Seeds for a calibrated table: branches out of the nominal reach by up to this much (the calibrated arm's
# reach differs by about its parameter deviations), and merging branches held this far (rad) from the merge.
_SEED_REACH_TOLERANCE = 0.02
_SEED_SPLIT = 0.02
_WRIST_SINGULAR = 1e-10  # |sin q5| below this: q6 is free (the pose error of any choice is below ~2e-10)
_DISTINCT = 1e-6  # rad: solutions closer than this (in every joint) are one
_EYE6 = np.eye(6)
# The 8 closed-form branches: shoulder (q1), wrist flip (sign of q5), elbow (sign of q3).
_BRANCH_SHOULDER = np.array([1.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0])
_BRANCH_WRIST = np.array([1.0, 1.0, -1.0, -1.0, 1.0, 1.0, -1.0, -1.0])
_BRANCH_ELBOW = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0])


def _link_placement(dh: DHParams, i: int) -> pin.SE3:
    """The fixed part of link `i`: RotX(alpha) TransX(a) RotY(beta) RotZ(offset) TransZ(d)."""
    T = (
        homogeneous(rot_x(dh.alpha[i]), (0.0, 0.0, 0.0))
        @ homogeneous(np.eye(3), (dh.a[i], 0.0, 0.0))
        @ homogeneous(rot_y(dh.beta[i]) @ rot_z(dh.theta_offset[i]), (0.0, 0.0, 0.0))
        @ homogeneous(np.eye(3), (0.0, 0.0, dh.d[i]))
    )
    return pin.SE3(T[:3, :3], T[:3, 3])


def _wrap(q: FloatArray) -> FloatArray:
    """Angles into [-pi, pi)."""
    return (q + math.pi) % math.tau - math.pi


def _distinct_modulo_tau(q: FloatArray) -> FloatArray:
    """Rows of `q` (n, 6) without repeats, two rows being one when they agree modulo 2 pi in every joint."""
    if len(q) < 2:
        return q
    diff = np.abs(_wrap(q[:, None, :] - q[None, :, :])).max(axis=-1)
    repeat: BoolArray = np.triu(diff < _DISTINCT, k=1).any(axis=0)  # row j repeats an earlier row i < j
    return q[~repeat]


def _joints(q: ArrayLike) -> FloatArray:
    array = np.asarray(q, dtype=float)
    if array.shape != (6,) or not np.all(np.isfinite(array)):
        raise ValueError(f"joint vector must be 6 finite numbers, got {np.asarray(q).tolist()}")
    return array


def _transform(T: ArrayLike) -> FloatArray:
    array = np.asarray(T, dtype=float)
    if array.shape != (4, 4) or not np.all(np.isfinite(array)):
        raise ValueError(f"pose must be a finite 4x4 matrix, got shape {array.shape}")
    return array


class ArmKinematics:
    """FK, Jacobians and all inverse-kinematics solutions of one i-series arm with its tool."""

    def __init__(self, dh: DHParams, lower: ArrayLike, upper: ArrayLike, tool_length: float = 0.24) -> None:
        self.dh = dh
        self.lower = _joints(lower)
        self.upper = _joints(upper)
        if np.any(self.lower >= self.upper):
            raise ValueError(f"joint lower limits {self.lower.tolist()} must be below the upper {self.upper.tolist()}")
        if not math.isfinite(tool_length):
            raise ValueError(f"tool_length must be finite, got {tool_length}")
        self.tool_length = float(tool_length)
        angle_dev, length_dev = dh.structure_deviation()
        if angle_dev > MAX_ANGLE_DEVIATION or length_dev > MAX_LENGTH_DEVIATION:
            raise ValueError(
                f"not an AUBO i-series DH table: it departs from the i-series structure by {angle_dev:.3g} rad "
                f"and {length_dev:.3g} m (at most {MAX_ANGLE_DEVIATION} rad and {MAX_LENGTH_DEVIATION} m)"
            )
        self.closed_form_exact = angle_dev < _EXACT and length_dev < _EXACT
        self._lengths = dh.closed_form_lengths()

        self.model = pin.Model()
        self.model.name = "aubo"
        placements = [_link_placement(dh, i) for i in range(6)]
        self._placements = [placement.homogeneous for placement in placements]
        parent = 0
        for i, placement in enumerate(placements):
            parent = self.model.addJoint(parent, pin.JointModelRZ(), placement, f"joint{i + 1}")
        self.model.lowerPositionLimit = self.lower.copy()
        self.model.upperPositionLimit = self.upper.copy()
        self._flange = self.model.addFrame(pin.Frame("flange", 6, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
        tool = pin.SE3(np.eye(3), np.array([0.0, 0.0, self.tool_length]))
        self._tcp = self.model.addFrame(pin.Frame("tcp", 6, tool, pin.FrameType.OP_FRAME))
        self._data = self.model.createData()
        self._tool_inverse = tool.inverse().homogeneous

        # Multiples of 2 pi that can bring an angle of [-pi, pi) within each joint's limits.
        self._shifts = [
            [math.tau * k for k in (-1, 0, 1) if lo - math.tau * k <= math.pi and hi - math.tau * k >= -math.pi]
            for lo, hi in zip(self.lower, self.upper, strict=True)
        ]
        self._shift_grid = np.array(list(itertools.product(*self._shifts)), dtype=float).reshape(-1, 6)
        self._shift_table = np.full((6, 3), np.nan)
        for j, shifts in enumerate(self._shifts):
            self._shift_table[j, : len(shifts)] = shifts

    @classmethod
    def from_config(cls, config: Config, dh: DHParams | None = None) -> ArmKinematics:
        """The configured model (or `dh`, e.g. read from the controller), joint limits and tool length."""
        arm = config.arm
        return cls(
            DHParams.for_model(arm.model) if dh is None else dh,
            np.radians(arm.joint_lower_limit_deg),
            np.radians(arm.joint_upper_limit_deg),
            config.tool.length,
        )

    # Forward kinematics and Jacobians (Pinocchio)

    def fk(self, q: ArrayLike) -> FloatArray:
        """TCP pose (4x4, base frame)."""
        return self._frame_pose(_joints(q), self._tcp)

    def fk_flange(self, q: ArrayLike) -> FloatArray:
        """Flange (DH frame 6) pose: what the controller's `getTcpPose` reports."""
        return self._frame_pose(_joints(q), self._flange)

    def frame_poses(self, q: ArrayLike) -> FloatArray:
        """DH frames 0 (base) to 6 (flange) as a (7, 4, 4) array."""
        pin.forwardKinematics(self.model, self._data, _joints(q))
        return np.stack([placement.homogeneous for placement in self._data.oMi])

    def frame_poses_batch(self, q: ArrayLike) -> FloatArray:
        """DH frames 0-6 for many joint vectors (..., 6) at once: (..., 7, 4, 4), same values as `frame_poses`.

        A numpy product of the links' fixed placements and joint rotations, for collision checks over
        thousands of configurations, where one Pinocchio call per configuration would dominate.
        """
        qs = np.asarray(q, dtype=float)
        if qs.shape[-1:] != (6,):
            raise ValueError(f"joint vectors must be a (..., 6) array, got shape {qs.shape}")
        flat = qs.reshape(-1, 6)
        frames = np.empty((len(flat), 7, 4, 4))
        frames[:, 0] = np.eye(4)
        for i in range(6):
            M = frames[:, i] @ self._placements[i]
            c, s = np.cos(flat[:, i, None]), np.sin(flat[:, i, None])
            frames[:, i + 1] = M
            frames[:, i + 1, :, 0] = c * M[:, :, 0] + s * M[:, :, 1]  # M @ RotZ(q): only columns x, y turn
            frames[:, i + 1, :, 1] = c * M[:, :, 1] - s * M[:, :, 0]
        return frames.reshape(*qs.shape[:-1], 7, 4, 4)

    def jacobian(self, q: ArrayLike, point: Literal["tcp", "flange"] = "tcp") -> FloatArray:
        """(6, 6) Jacobian of the TCP or flange origin: rows [linear; angular], base-frame axes."""
        if point not in ("tcp", "flange"):
            raise ValueError(f"point must be 'tcp' or 'flange', got {point!r}")
        frame = self._tcp if point == "tcp" else self._flange
        return np.array(pin.computeFrameJacobian(self.model, self._data, _joints(q), frame, pin.LOCAL_WORLD_ALIGNED))

    def point_jacobian(self, q: ArrayLike, frame: int, offset: ArrayLike) -> FloatArray:
        """(3, 6) linear Jacobian (base-frame axes) of the point at `offset` in DH frame `frame` (0-6)."""
        if not (isinstance(frame, int | np.integer) and 0 <= frame <= 6):
            raise ValueError(f"frame must be a DH frame index 0-6, got {frame!r}")
        r_local = np.asarray(offset, dtype=float)
        if r_local.shape != (3,):
            raise ValueError(f"offset must be 3 numbers, got {np.asarray(offset).tolist()}")
        if frame == 0:
            return np.zeros((3, 6))
        pin.computeJointJacobians(self.model, self._data, _joints(q))
        J = pin.getJointJacobian(self.model, self._data, int(frame), pin.LOCAL_WORLD_ALIGNED)
        rx, ry, rz = self._data.oMi[int(frame)].rotation @ r_local
        skew = np.array([[0.0, -rz, ry], [rz, 0.0, -rx], [-ry, rx, 0.0]])
        J_point: FloatArray = J[:3] - skew @ J[3:]  # v_point = v_origin + omega x r = J_v qd - [r]x J_w qd
        return J_point

    def manipulability(self, q: ArrayLike) -> float:
        """sqrt(det(J J^T)) of the TCP Jacobian (eq. 5); for the square 6x6 Jacobian that is |det J|."""
        return abs(float(np.linalg.det(self.jacobian(q))))

    def within_limits(self, q: ArrayLike) -> bool:
        """Every joint within [lower, upper] (inclusive)."""
        q = _joints(q)
        return bool(np.all(q >= self.lower) and np.all(q <= self.upper))

    # Inverse kinematics

    def ik(self, T_tcp: ArrayLike, q_ref: ArrayLike | None = None) -> FloatArray:
        """All joint solutions (n, 6) within limits that put the TCP at `T_tcp`; (0, 6) if none.

        Solutions are distinct (by more than 1e-6 rad in some joint), sorted by distance to `q_ref` when
        given. At a wrist singularity `q_ref[5]` picks the representative of the free `q6`.
        """
        return self.ik_flange(_transform(T_tcp) @ self._tool_inverse, q_ref)

    def ik_flange(self, T_flange: ArrayLike, q_ref: ArrayLike | None = None) -> FloatArray:
        """All solutions (n, 6) within limits for a flange (DH frame 6) pose, as `ik`."""
        T = _transform(T_flange)
        reference = None if q_ref is None else _joints(q_ref)
        q6_free = 0.0 if reference is None else float(reference[5])
        if self.closed_form_exact:
            candidates, valid = self._closed_form(T[None], np.array([q6_free]))
            q = candidates[0][valid[0]]
        else:
            q = _wrap(self._refine_seeds(T, q6_free, self._flange))
        return self._within_limits_sorted(q, reference)

    def ik_batch(self, T_tcp: ArrayLike, q_ref: ArrayLike | None = None) -> list[FloatArray]:
        """`ik` of every TCP pose of an (N, 4, 4) stack, the same reference for all: one closed-form pass
        for the whole stack (numpy's cost is per call), where `ik` makes one per pose."""
        T = np.asarray(T_tcp, dtype=float)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ValueError(f"poses must be an (N, 4, 4) array, got shape {T.shape}")
        if not self.closed_form_exact or not len(T):
            return [self.ik(pose, q_ref) for pose in T]
        reference = None if q_ref is None else _joints(q_ref)
        q6_free = 0.0 if reference is None else float(reference[5])
        candidates, valid = self._closed_form(T @ self._tool_inverse, np.full(len(T), q6_free))
        return [self._within_limits_sorted(q[ok], reference) for q, ok in zip(candidates, valid, strict=True)]

    def _within_limits_sorted(self, q: FloatArray, reference: FloatArray | None) -> FloatArray:
        """Distinct solutions (and their representations shifted by 2 pi) within limits, nearest `reference` first."""
        q = _distinct_modulo_tau(q)
        if len(self._shift_grid) > 1:
            q = (q[:, None, :] + self._shift_grid).reshape(-1, 6)
        q = q[((q >= self.lower) & (q <= self.upper)).all(axis=1)]
        if reference is not None and len(q) > 1:
            q = q[np.argsort(((q - reference) ** 2).sum(axis=1), kind="stable")]
        return q

    def reachable(self, T_tcp: ArrayLike) -> BoolArray:
        """Whether each TCP pose of a (..., 4, 4) stack has an IK solution within limits (vectorised).

        Decided on the closed form's exact table, so with calibrated parameters it is exact only to their
        sub-millimetre deviations: meant for workspace maps and planning filters.
        """
        T = np.asarray(T_tcp, dtype=float)
        if T.shape[-2:] != (4, 4):
            raise ValueError(f"poses must be a (..., 4, 4) array, got shape {T.shape}")
        flat = (T.reshape(-1, 4, 4)) @ self._tool_inverse
        q, valid = self._closed_form(flat, np.zeros(len(flat)))
        shifted = q[..., None] + self._shift_table  # (N, 8, 6, 3), NaN where no shift applies
        lower, upper = self.lower[:, None], self.upper[:, None]
        joint_ok = ((shifted >= lower) & (shifted <= upper)).any(axis=-1).all(axis=-1)
        reachable: BoolArray = (valid & joint_ok).any(axis=-1).reshape(T.shape[:-2])
        return reachable

    def refine(
        self, q_seed: ArrayLike, T_tcp: ArrayLike, iterations: int = 20, tolerance: float = 1e-12
    ) -> FloatArray | None:
        """Damped Newton from `q_seed` to the TCP pose `T_tcp` on this (possibly calibrated) model.

        Returns the joint vector once the pose error (m, rad) is below `tolerance`, None if it does not
        converge within `iterations` (unreachable, or a seed too far). Joint limits are not applied.
        """
        return self._refine(_joints(q_seed).copy(), _transform(T_tcp), self._tcp, iterations, tolerance)

    def _frame_pose(self, q: FloatArray, frame: int) -> FloatArray:
        pin.forwardKinematics(self.model, self._data, q)
        pose: FloatArray = pin.updateFramePlacement(self.model, self._data, frame).homogeneous
        return pose

    def _refine(
        self, q: FloatArray, T: FloatArray, frame: int, iterations: int = 20, tolerance: float = 1e-12
    ) -> FloatArray | None:
        """Levenberg-Marquardt on the pose error [position; rotation vector] with base-frame Jacobians.

        The damping shrinks after every step that lowers the error (Gauss-Newton, quadratic near the
        solution) and grows after one that does not (safe steps from a seed near a singularity).
        """
        error = self._pose_error(q, T, frame)
        squared, damping = float(error @ error), 1e-12
        for _ in range(iterations):
            if squared < tolerance * tolerance:
                return q
            J = pin.computeFrameJacobian(self.model, self._data, q, frame, pin.LOCAL_WORLD_ALIGNED)
            _, step, info = lapack.dposv(J.T @ J + damping * _EYE6, J.T @ error)
            candidate = q + step
            candidate_error = self._pose_error(candidate, T, frame)
            candidate_squared = float(candidate_error @ candidate_error)
            if info == 0 and candidate_squared < squared:
                q, error, squared, damping = candidate, candidate_error, candidate_squared, max(damping * 0.1, 1e-15)
            else:
                damping *= 10.0
        return q if squared < tolerance * tolerance else None

    def _pose_error(self, q: FloatArray, T: FloatArray, frame: int) -> FloatArray:
        pin.forwardKinematics(self.model, self._data, q)
        current = pin.updateFramePlacement(self.model, self._data, frame)
        return np.concatenate((T[:3, 3] - current.translation, orientation_error(T[:3, :3], current.rotation)))

    def _refine_seeds(self, T: FloatArray, q6_free: float, frame: int) -> FloatArray:
        """Solutions on a calibrated table, refined from the nominal closed form's branches.

        Branches just out of the nominal reach seed too (clamped onto its boundary), and branches that
        merge on the nominal table (shoulder, elbow or wrist singularity) are held `_SEED_SPLIT` apart,
        so each converges to its own solution of the calibrated arm, where they may not merge.
        """
        seeds, valid = self._closed_form(T[None], np.array([q6_free]), _SEED_REACH_TOLERANCE, _SEED_SPLIT)
        refined = [self._refine(seed, T, frame) for seed in seeds[0][valid[0]]]
        return np.array([q for q in refined if q is not None], dtype=float).reshape(-1, 6)

    def _closed_form(
        self, T: FloatArray, q6_free: FloatArray, tolerance: float = _REACH_TOLERANCE, split: float = 0.0
    ) -> tuple[FloatArray, BoolArray]:
        """The 8 branches for N flange poses (N, 4, 4): joints (N, 8, 6) in [-pi, pi) and validity (N, 8).

        `tolerance` is how far out of reach (in the sine or cosine of the shoulder and elbow angles) a
        branch is clamped onto the boundary instead of rejected; `split` keeps paired branches at least
        twice that apart (rad) near their merge points (both only for seeds of a calibrated table).

        Each column of the (N, 8) arrays is one branch (signs in `_BRANCH_*`). Every step is an
        elementwise formula on whole arrays: numpy's cost here is per call, not per element, so the
        steps project all flange axes at once instead of forming 4x4 products. Invalid branches hold
        finite values to ignore.
        """
        d1, d2, a2, a3, d5, d6 = self._lengths
        C = T[:, :3, :].copy()  # columns: flange x, y, z axes and origin
        C[:, :, 3] -= d6 * C[:, :, 2]  # origin -> wrist point p5 (axes 5 and 6 meet there)

        # q1: the arm plane (normal z2 = (sin q1, -cos q1, 0)) contains p5: rho sin(q1 - bearing) = d2.
        rho = np.hypot(C[:, 0, 3], C[:, 1, 3])
        ratio = d2 / np.maximum(rho, 1e-300)
        shoulder = np.arcsin(np.minimum(ratio, math.cos(split)))
        bearing = np.arctan2(C[:, 1, 3], C[:, 0, 3])
        q1 = (bearing + math.pi / 2)[:, None] + _BRANCH_SHOULDER * (shoulder - math.pi / 2)[:, None]
        s1, c1 = np.sin(q1)[:, None], np.cos(q1)[:, None]

        # Components of x6, y6, z6, p5 along z2 and along x2' = (-c1, -s1, 0); frame 2' is frame 1 turned by
        # alpha1 = -pi/2, the plane of the planar sub-chain, with y2' = -z.
        cx, cy = C[:, 0, :, None], C[:, 1, :, None]
        x6_z2, y6_z2, z6_z2, _ = (cx * s1 - cy * c1).transpose(1, 0, 2)
        x6_u, y6_u, z6_u, p5_u = (-(cx * c1 + cy * s1)).transpose(1, 0, 2)
        x6_h, y6_h, z6_h, p5_h = (C[:, 2, i : i + 1] for i in range(4))  # heights (base z)

        # q5: cos q5 = z6 . z2, |sin q5| = the part of z6 across z2 (atan2 keeps q5 ~ 0 exact, acos would not).
        # q6: x6 . z2 = -sin q5 cos q6, y6 . z2 = sin q5 sin q6.
        sin_q5 = np.hypot(z6_u, z6_h)
        q5 = np.arctan2(sin_q5, z6_z2)
        if split:
            q5 = np.clip(q5, split, math.pi - split)
        q5 = _BRANCH_WRIST * q5
        s5, c5 = np.sin(q5), np.cos(q5)
        sign = np.sign(s5)
        q6 = np.arctan2(sign * y6_z2, -sign * x6_z2)
        wrist_singular = sin_q5 < _WRIST_SINGULAR
        if wrist_singular.any():
            q6_singular = self._free_q6(q6_free, x6_u, x6_h, y6_u, y6_h, p5_u, d1 - p5_h)
            q6 = np.where(wrist_singular, q6_singular, q6)
        s6, c6 = np.sin(q6), np.cos(q6)

        # Frame 4: origin p4 = p5 - d5 z5 with z5 = s6 x6 + c6 y6; x axis x4 = c5 (c6 x6 - s6 y6) + s5 z6.
        x = p5_u - d5 * (s6 * x6_u + c6 * y6_u)
        y = d1 - p5_h + d5 * (s6 * x6_h + c6 * y6_h)
        psi = np.arctan2(-(c5 * (c6 * x6_h - s6 * y6_h) + s5 * z6_h), c5 * (c6 * x6_u - s6 * y6_u) + s5 * z6_u)

        # Planar 2-link in frame 2': angles phi1 = q2 - pi/2, phi2 = -q3, phi3 = q4 - pi/2.
        cos_elbow = (x * x + y * y - (a2 * a2 + a3 * a3)) / (2.0 * a2 * a3)
        limit = math.cos(split)
        phi2 = _BRANCH_ELBOW * np.arccos(np.maximum(np.minimum(cos_elbow, limit), -limit))
        phi1 = np.arctan2(y, x) - np.arctan2(a3 * np.sin(phi2), a2 + a3 * np.cos(phi2))

        q = np.empty((len(T), 8, 6))
        q[..., 0] = q1
        q[..., 1] = phi1 + math.pi / 2
        q[..., 2] = -phi2
        q[..., 3] = psi - phi1 - phi2 + math.pi / 2
        q[..., 4] = q5
        q[..., 5] = q6
        valid = (ratio <= 1.0 + tolerance)[:, None] & (np.abs(cos_elbow) <= 1.0 + tolerance)
        return _wrap(q), valid

    def _free_q6(
        self,
        q6_ref: FloatArray,
        x6_u: FloatArray,
        x6_h: FloatArray,
        y6_u: FloatArray,
        y6_h: FloatArray,
        p5_u: FloatArray,
        p5_y: FloatArray,
    ) -> FloatArray:
        """q6 at a wrist singularity: the reachable value nearest `q6_ref` (N,), as (N, 8).

        With z6 parallel to the joint-2-4 axes, x6 and y6 lie in the arm plane and q6 only turns z5 =
        s6 x6 + c6 y6 in it, moving the wrist origin p4 = p5 - d5 z5 on a circle of radius d5 around p5.
        The elbow reaches p4 when |a2 - a3| <= |p4| <= a2 + a3, an arc of that circle; the direction of
        z5 is clamped into it so the rest of the arm can close the pose (planar coordinates of frame 2').
        """
        _, _, a2, a3, d5, _ = self._lengths
        X = (x6_u, -x6_h)  # x6 and y6 in the plane (orthonormal there at the singularity)
        Y = (y6_u, -y6_h)
        r5 = np.maximum(np.hypot(p5_u, p5_y), 1e-300)
        theta5 = np.arctan2(p5_y, p5_u)
        # |p5 - d5 z5|^2 = r5^2 + d5^2 - 2 d5 r5 cos(gamma - theta5), gamma the direction of z5.
        far = (r5 * r5 + d5 * d5 - (a2 + a3) ** 2) / (2.0 * d5 * r5)
        near = (r5 * r5 + d5 * d5 - (a2 - a3) ** 2) / (2.0 * d5 * r5)
        least = np.arccos(np.clip(near, -1.0, 1.0))
        most = np.arccos(np.clip(far, -1.0, 1.0))
        s6, c6 = np.sin(q6_ref)[:, None], np.cos(q6_ref)[:, None]
        gamma_ref = np.arctan2(s6 * X[1] + c6 * Y[1], s6 * X[0] + c6 * Y[0])
        offset = _wrap(gamma_ref - theta5)
        gamma = theta5 + np.where(offset < 0.0, -1.0, 1.0) * np.clip(np.abs(offset), least, np.maximum(least, most))
        cos_g, sin_g = np.cos(gamma), np.sin(gamma)
        q6: FloatArray = np.arctan2(cos_g * X[0] + sin_g * X[1], cos_g * Y[0] + sin_g * Y[1])
        return q6
