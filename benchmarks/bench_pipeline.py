"""From a look to a stream the servo loop can send: the time of each stage, per pick.

    .venv/bin/python benchmarks/bench_pipeline.py [--scenes N] [--seed S]

Each scene of `sim_drivers.scene_families.bench_scene` is planned as the daemon's worker plans it:
the environment model (cloud -> stems), OPS (stems -> waypoints), the controller's rollout with its
re-timing (waypoints -> trajectory) and the plan acceptance (`control.acceptance`: the joint-limit
margin and the servo stream check). Whether the picks succeed is `harvestd bench`'s to judge; this
prints where the time goes, wall and CPU, beside the machine's steal over the run.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from harvestd.benchmarking.machine import CpuWatch
from harvestd.config import Config
from harvestd.control.acceptance import accepted
from harvestd.control.limiter import JointLimits
from harvestd.control.ops import OpsPlanner
from harvestd.control.pick_plan import plan_pick_ops
from sim_drivers.scene_families import bench_scene

STAGES = ("environment", "OPS", "rollout", "acceptance", "total")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=45)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    config = Config()
    planner = OpsPlanner(config)
    limits = JointLimits.from_arm_config(config.arm)
    wall: dict[str, list[float]] = {s: [] for s in STAGES}
    cpu_total: list[float] = []
    streamed = 0
    cpu = CpuWatch.started()
    for seed in range(args.seed, args.seed + args.scenes):
        scene = bench_scene(seed, config)
        started, started_cpu = time.perf_counter(), time.thread_time()
        pick, ops, _ = plan_pick_ops(scene.cloud, scene.pick_point, scene.q_init, scene.place_point, config, planner)
        accepting = time.perf_counter()
        pick = accepted(pick, limits)
        done = time.perf_counter()
        if not pick.ok:  # refusals end early: only the picks that reach a stream are timed
            continue
        streamed += 1
        cpu_total.append(time.thread_time() - started_cpu)
        wall["environment"].append(ops.environment_time_s)
        wall["OPS"].append(ops.plan_time_s)
        wall["rollout"].append(pick.rollout_time_s or 0.0)
        wall["acceptance"].append(done - accepting)
        wall["total"].append(done - started)

    print(f"{streamed} of {args.scenes} scenes (seeds {args.seed}-{args.seed + args.scenes - 1}) reach a stream")
    print(f"{'stage':<12} {'median ms':>10} {'p95 ms':>10}")
    for stage in STAGES:
        values = 1000 * np.asarray(wall[stage])
        print(f"{stage:<12} {np.median(values):10.1f} {np.percentile(values, 95):10.1f}")
    print(f"{'total (cpu)':<12} {1000 * np.median(cpu_total):10.1f} {1000 * np.percentile(cpu_total, 95):10.1f}")
    print(
        f"wall clock on {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}, "
        f"VM steal {100 * cpu.steal():.1f} % of the CPU time over the run"
    )


if __name__ == "__main__":
    main()
