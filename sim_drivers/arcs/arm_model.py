"""The simulated arm's geometry: `getTcpPose` and `getKinematicsParam`.

The simulated arm moves exactly on the published (nominal) DH table of its model, so `getTcpPose`
is the nominal flange pose (no tool offset is configured on the controller), the same geometry the
simulated greenhouse uses. `getKinematicsParam(real=true)` reports a calibrated table as a real
controller does: the nominal one plus small offsets drawn from a seeded generator (tenths of a
millimetre, tenths of a milliradian, a `beta` tilt on the parallel joints), enough to break the
closed form's exact assumptions so that a client's numeric refinement is exercised.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from harvestd.control.dh_params import DHParams
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.transforms import matrix_to_pose

LENGTH_SIGMA_M = 1e-4
ANGLE_SIGMA_RAD = 2e-4
PARALLEL_JOINTS = (2, 3)  # joints 3 and 4 (0-based), whose axes are parallel to joint 2's


class ArmModel:
    def __init__(self, model: str, calibration_seed: int) -> None:
        self.nominal = DHParams.for_model(model)
        self.calibrated = _calibrate(self.nominal, calibration_seed)
        self._kinematics = ArmKinematics(self.nominal, lower=[-math.pi] * 6, upper=[math.pi] * 6)

    def flange_pose(self, q: NDArray[np.float64]) -> list[float]:
        """`[x, y, z, rx, ry, rz]` of the flange, ZYX Euler angles."""
        return matrix_to_pose(self._kinematics.fk_flange(q)).tolist()

    def kinematics_param(self, real: bool) -> dict[str, list[float]]:
        """The DH table in `getKinematicsParam` form; `real` adds the calibration offsets."""
        dh = self.calibrated if real else self.nominal
        return {
            "a": list(dh.a),
            "alpha": list(dh.alpha),
            "d": list(dh.d),
            "theta": list(dh.theta_offset),
            "beta": list(dh.beta),
        }


def _calibrate(dh: DHParams, seed: int) -> DHParams:
    rng = np.random.default_rng(seed)
    beta = np.zeros(6)
    beta[list(PARALLEL_JOINTS)] = rng.normal(0.0, ANGLE_SIGMA_RAD, len(PARALLEL_JOINTS))
    return DHParams(
        alpha=tuple(np.add(dh.alpha, rng.normal(0.0, ANGLE_SIGMA_RAD, 6))),
        a=tuple(np.add(dh.a, rng.normal(0.0, LENGTH_SIGMA_M, 6))),
        d=tuple(np.add(dh.d, rng.normal(0.0, LENGTH_SIGMA_M, 6))),
        theta_offset=tuple(np.add(dh.theta_offset, rng.normal(0.0, ANGLE_SIGMA_RAD, 6))),
        beta=tuple(beta),
    )
