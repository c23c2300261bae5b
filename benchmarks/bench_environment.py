"""The environment model on raw clouds of ~20,000 points: time and accuracy of the stem fits.

    .venv/bin/python benchmarks/bench_environment.py [--scenes N] [--points P]

Clouds come from the simulated greenhouse (`sim_drivers.stem_cloud.sample_stem_cloud`) around the pick
point of `pick_scene(seed)`, with the depth-pixel pitch chosen so that each holds about P points (the
scenes' own clouds hold 2,000-10,000). Reported: the median and p90 time of `build_environment_model`
(crop, voxel and radius filters, DBSCAN of eq. 2, fits of eq. 3), and the error of the fitted stem
centres at the pick height against the nearest true stem, over the true stems within 0.2 m of the pick
point. Timings are wall-clock and this thread's CPU time, on a shared machine: quote them with its load.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from harvestd.config import Config
from harvestd.vision.environment import build_environment_model
from harvestd.vision.point_cloud import CropBox
from sim_drivers.greenhouse import pick_scene
from sim_drivers.stem_cloud import PIXEL_PITCH, sample_stem_cloud


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--points", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    config = Config()
    camera = np.array(config.camera.base_from_camera_xyz)
    times, cpu, errors, sizes, found, truths = [], [], [], [], 0, 0
    for seed in range(args.scenes):
        scene = pick_scene(seed, config)
        pick = scene.pick_point
        rng = np.random.default_rng(seed)
        pitch = PIXEL_PITCH * np.sqrt(len(scene.cloud) / args.points)  # points scale with 1 / pitch^2
        box = CropBox.around(pick, config.environment)
        cloud = sample_stem_cloud(scene.greenhouse.stems, box, camera, rng, pixel_pitch=pitch)
        sizes.append(len(cloud))
        for _ in range(args.repeats):
            started, started_cpu = time.perf_counter(), time.thread_time()
            model = build_environment_model(cloud, pick, config.environment, camera)
            times.append(time.perf_counter() - started)
            cpu.append(time.thread_time() - started_cpu)
        for stem in scene.greenhouse.stems:
            axis = stem.centre(pick[2])
            if np.hypot(*(axis[:2] - pick[:2])) > 0.2:
                continue
            truths += 1
            distances = [np.linalg.norm(s.centre(pick[2])[:2] - axis[:2]) for s in model.stems]
            if distances and min(distances) < 0.02:
                found += 1
                errors.append(min(distances))
    e = 1000 * np.array(errors)
    print(f"environment model on {args.scenes} greenhouse clouds of {np.median(sizes):.0f} points (median)")
    print(f"  time     median {1000 * np.median(times):6.1f} ms  p90 {1000 * np.percentile(times, 90):6.1f} ms (wall)")
    print(
        f"  CPU time median {1000 * np.median(cpu):6.1f} ms  p90 {1000 * np.percentile(cpu, 90):6.1f} ms (this thread)"
    )
    print(f"  stems within 0.2 m of the pick point: {truths}, fitted (centre within 20 mm): {found}")
    print(
        f"  centre error at the pick height: median {np.median(e):.2f} mm, p90 {np.percentile(e, 90):.2f} mm, ", end=""
    )
    print(f"max {e.max():.2f} mm")
    print(f"  load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
