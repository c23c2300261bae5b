"""Kinematics speed: per-call time of IK (all solutions), FK + TCP Jacobian, manipulability.

Run: `.venv/bin/python benchmarks/bench_kinematics.py [--calls N] [--workspace]`. Prints the median and 99th
percentile of single calls over random reachable poses of the default aubo_i3, plus the batched `reachable`
test and IK on a calibrated (getKinematicsParam real=true-like) table. Figures depend on the machine's load:
other processes on the 2 cores show up in p99 first.

`--workspace` also prints where pick poses (tool z horizontal, tool y down) are reachable within the
configured limits: the ranges of horizontal distance rho from the J1 axis per TCP height z and per
difference between the approach yaw theta and the point's bearing (for bearings and yaws within +-60
degrees only that difference matters, as J1 stays far from its limits).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable, Sequence

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads BLAS: one thread for small matrices

import numpy as np

from harvestd.config import Config
from harvestd.control.dh_params import DHParams
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.transforms import approach_pose


def per_call_us(call: Callable[[object], object], inputs: Sequence[object]) -> np.ndarray:
    times = np.empty(len(inputs))
    for i, x in enumerate(inputs):
        start = time.perf_counter()
        call(x)
        times[i] = time.perf_counter() - start
    return times * 1e6


def report(name: str, times_us: np.ndarray) -> None:
    print(f"{name:44s} median {np.median(times_us):8.1f} us   p99 {np.percentile(times_us, 99):8.1f} us")


def reachable_rho_ranges(kin: ArmKinematics, z: float, yaw_offset: float, rhos: np.ndarray) -> str:
    """Reachable intervals of rho for pick points straight ahead (bearing 0) approached at `yaw_offset`."""
    poses = np.stack([approach_pose((0.0, -rho, z), yaw_offset) for rho in rhos])
    ok = np.flatnonzero(kin.reachable(poses))
    if len(ok) == 0:
        return "-"
    runs = np.split(ok, np.flatnonzero(np.diff(ok) > 1) + 1)
    return ",".join(f"{rhos[r[0]]:.2f}-{rhos[r[-1]]:.2f}" for r in runs)


def print_workspace(kin: ArmKinematics) -> None:
    offsets = (0, 10, 20, 30, 45, 60)
    rhos = np.arange(0.0, 1.0001, 0.005)
    print("\nreachable rho (m) of pick poses; columns: |theta - bearing| in degrees")
    print("z (m)  " + "".join(f"{d:>21d}" for d in offsets))
    for z in np.arange(-0.1, 0.651, 0.05):
        cells = (reachable_rho_ranges(kin, z, math.radians(d), rhos) for d in offsets)
        print(f"{z:+.2f}  " + "".join(f"{c:>21s}" for c in cells))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=5000)
    parser.add_argument("--workspace", action="store_true", help="print the reachable pick workspace too")
    args = parser.parse_args()

    kin = ArmKinematics.from_config(Config())
    rng = np.random.default_rng(0)
    qs = rng.uniform(kin.lower, kin.upper, (args.calls, 6))
    poses = [kin.fk(q) for q in qs]
    refs = list(qs + rng.normal(0.0, 0.2, qs.shape))

    for q in qs[:100]:  # warm-up
        kin.ik(kin.fk(q), q)
    solutions = [len(kin.ik(T)) for T in poses[:1000]]
    print(f"aubo_i3, +-175 degrees, {args.calls} calls; {np.mean(solutions):.2f} solutions per pose on average")
    report("ik(T, q_ref): all solutions", per_call_us(lambda i: kin.ik(poses[i], refs[i]), range(args.calls)))
    report("fk(q) + jacobian(q)", per_call_us(lambda q: (kin.fk(q), kin.jacobian(q)), qs))
    report("fk(q)", per_call_us(kin.fk, qs))
    report("manipulability(q)", per_call_us(kin.manipulability, qs))
    report("point_jacobian(q, 6, offset)", per_call_us(lambda q: kin.point_jacobian(q, 6, (0, 0, 0.18)), qs))
    report("frame_poses(q)", per_call_us(kin.frame_poses, qs))

    start = time.perf_counter()
    kin.frame_poses_batch(qs)
    print(f"{'frame_poses_batch(all q), per q':44s} {(time.perf_counter() - start) / len(qs) * 1e6:8.1f} us")

    batch = np.stack(poses[:1000])
    start = time.perf_counter()
    kin.reachable(batch)
    print(f"{'reachable(1000 poses), per pose':44s} {(time.perf_counter() - start) * 1e3:8.1f} us")

    rng_cal = np.random.default_rng(1)
    reply = {
        "a": [0, -0.000126, 0.40863, 0.37576, -0.00019, 0.000037],
        "alpha": list(
            np.array([0, -math.pi / 2, math.pi, math.pi, -math.pi / 2, math.pi / 2]) + rng_cal.normal(0, 1e-3, 6)
        ),
        "d": [0.122, 0.12155, -0.0000477, 0.0000477, 0.10288, 0.116],
        "theta": list(np.array([math.pi, -math.pi / 2, 0, -math.pi / 2, 0, 0]) + rng_cal.normal(0, 1e-3, 6)),
        "beta": list(rng_cal.normal(0, 1e-3, 6)),
    }
    calibrated = ArmKinematics(DHParams.from_controller(reply), kin.lower, kin.upper)
    n = min(args.calls, 500)
    cal_poses = [calibrated.fk(q) for q in qs[:n]]
    report(
        "ik on a calibrated i5 table (LM-refined)", per_call_us(lambda i: calibrated.ik(cal_poses[i], qs[i]), range(n))
    )
    if args.workspace:
        print_workspace(kin)


if __name__ == "__main__":
    main()
