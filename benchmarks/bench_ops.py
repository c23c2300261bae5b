"""OPS on simulated greenhouse scenes: success, collisions, plan time, trajectory and cycle times.

    .venv/bin/python benchmarks/bench_ops.py [--scenes N] [--seed S] [--verbose]

For each scene of `sim_drivers.greenhouse.pick_scene(seed)` the pick is planned from its cloud as
`harvestd plan` does (OPS plan, then the controller's rollout), and judged against the greenhouse's
ground truth: success is a trajectory that reaches the pick pose within 5 mm with the approach axis
within 2 degrees of horizontal, no sample of which has the arm (or, from the first retract sample on,
the held truss) touching a true stem. Every sample's joint position, speed, acceleration and jerk are
checked against the limits too, and how straight the TCP comes onto the pick along its approach axis
(the farthest it strays from the axis within 2 and 5 cm of the pick). Plan time covers stem model ->
sub-spaces -> pose -> waypoints (as `harvestd bench` times every planner); the environment model
(cloud -> stems) and the rollout's compute time (it stands in for real-time execution) are reported
apart.
Timings are wall-clock and CPU time on a shared machine: quote them with its load.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections import Counter

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from harvestd.config import Config
from harvestd.control.collision import RobotCapsules, StemObstacles
from harvestd.control.limiter import JointLimits
from harvestd.control.ops import OpsPlanner
from harvestd.control.pick_plan import plan_pick_ops
from harvestd.control.rollout import trajectory_clearance
from sim_drivers.greenhouse import pick_scene

POSITION_TOLERANCE = 0.005  # m
AXIS_TOLERANCE = math.radians(2.0)


def within_limits(q: np.ndarray, dt: float, limits: JointLimits) -> bool:
    """Position, speed, acceleration and jerk of the sampled stream, with a 1 % numerical allowance."""
    lower, upper = np.asarray(limits.lower), np.asarray(limits.upper)
    if np.any(q < lower - 1e-9) or np.any(q > upper + 1e-9):
        return False
    qd = np.diff(q, axis=0) / dt
    qdd = np.diff(qd, axis=0) / dt
    qddd = np.diff(qdd, axis=0) / dt
    return bool(
        np.all(np.abs(qd) <= 1.01 * np.asarray(limits.max_velocity))
        and np.all(np.abs(qdd) <= 1.01 * np.asarray(limits.max_acceleration))
        and np.all(np.abs(qddd) <= 1.01 * np.asarray(limits.max_jerk))
    )


def off_axis(q: np.ndarray, phase: tuple[str, ...], kinematics: object, within: float) -> float:
    """The farthest the TCP strays from the approach axis at the cut over the approach samples within
    `within` of the pick (m)."""
    labels = np.asarray(phase)
    at_cut = kinematics.fk(q[int(np.flatnonzero(labels == "cut")[-1])])  # type: ignore[attr-defined]
    tcp = np.array([kinematics.fk(x)[:3, 3] for x in q[labels == "approach"]]) - at_cut[:3, 3]  # type: ignore[attr-defined]
    near = tcp[np.linalg.norm(tcp, axis=1) <= within]
    if not len(near):
        return 0.0
    along = near @ at_cut[:3, 2]
    return float(np.linalg.norm(near - along[:, None] * at_cut[:3, 2], axis=1).max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args()

    config = Config()
    planner = OpsPlanner(config)
    kinematics = planner.kinematics
    capsules = RobotCapsules.from_tool_config(config.tool)
    limits = JointLimits.for_plans(config)
    outcomes: Counter[str] = Counter()
    plan_times, plan_cpu, rollout_times, durations, cycles, lifts = [], [], [], [], [], []
    off_axis_mm: list[tuple[float, float]] = []  # within 2 cm, within 5 cm of the pick
    environment_times: list[float] = []
    started = time.perf_counter()
    for seed in range(args.seed, args.seed + args.scenes):
        scene = pick_scene(seed, config)
        plan, ops, result = plan_pick_ops(
            scene.cloud, scene.pick_point, scene.q_init, scene.place_point, config, planner
        )
        plan_times.append(ops.plan_time_s)
        environment_times.append(ops.environment_time_s)
        started_cpu = time.thread_time()  # the same plan again, timed in CPU time (less hit by the machine's load)
        planner.plan_with_stems(ops.stems, scene.pick_point, scene.q_init, scene.place_point)
        plan_cpu.append(time.thread_time() - started_cpu)
        if plan.trajectory is None or result is None:
            outcomes["refused"] += 1
            if args.verbose:
                print(f"seed {seed}: refused: {plan.reason}")
            continue
        rollout_times.append(plan.rollout_time_s or 0.0)
        truth = StemObstacles(scene.greenhouse.stems)
        clear = trajectory_clearance(result.trajectory, kinematics, truth, capsules)
        touched = bool(clear.min() <= 0.0)
        reached = result.pick_position_error <= POSITION_TOLERANCE and result.pick_tilt_error <= AXIS_TOLERANCE
        limited = within_limits(result.trajectory.q, result.trajectory.dt, limits)
        if touched:
            outcomes["collision"] += 1
        elif not reached:
            outcomes["missed pick pose"] += 1
        elif not limited:
            outcomes["limits exceeded"] += 1
        else:
            outcomes["success"] += 1
            durations.append(plan.duration_s)
            cycles.append(plan.cycle_time_s)
            lifts.append(ops.chosen.lift if ops.chosen else 0.0)
            q, phase = result.trajectory.q, result.trajectory.phase
            off_axis_mm.append(tuple(1000 * off_axis(q, phase, kinematics, d) for d in (0.02, 0.05)))  # type: ignore[arg-type]
        if args.verbose and (touched or not reached or not limited):
            phase = result.trajectory.phase[int(np.argmin(clear))]
            print(f"seed {seed}: touched {touched} ({clear.min() * 1000:.1f} mm in {phase}), reached {reached}", end="")
            print(f", limits {limited}")

    n = args.scenes
    print(
        f"OPS on {n} greenhouse scenes (seeds {args.seed}-{args.seed + n - 1}), {time.perf_counter() - started:.0f} s"
    )
    for name, count in sorted(outcomes.items()):
        print(f"  {name:18s} {count:5d}  {100.0 * count / n:6.2f} %")
    median = 1000 * np.median(environment_times)
    print(f"  environment    median {median:6.1f} ms (wall; cloud -> stem model, before any planner)")
    median, p90 = 1000 * np.median(plan_times), 1000 * np.percentile(plan_times, 90)
    print(f"  plan time      median {median:6.1f} ms  p90 {p90:6.1f} ms (wall)")
    median, p90 = 1000 * np.median(plan_cpu), 1000 * np.percentile(plan_cpu, 90)
    print(f"  plan CPU time  median {median:6.1f} ms  p90 {p90:6.1f} ms (this thread)")
    if rollout_times:
        print(f"  rollout time   median {np.median(rollout_times):6.2f} s")
    if durations:
        print(f"  trajectory     median {np.median(durations):6.2f} s  p90 {np.percentile(durations, 90):6.2f} s")
        print(f"  cycle time     median {np.median(cycles):6.2f} s  p90 {np.percentile(cycles, 90):6.2f} s")
        print(f"  picks lifting the truss: {np.count_nonzero(np.asarray(lifts) > 0)}")
        for k, within in enumerate((2, 5)):
            off = np.array([o[k] for o in off_axis_mm])
            print(
                f"  off the approach axis within {within} cm of the pick: median {np.median(off):5.1f} mm"
                f"  p90 {np.percentile(off, 90):5.1f} mm  max {off.max():5.1f} mm"
            )
    print(f"  load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
