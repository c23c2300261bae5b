"""Simulated D415 speed, and the deprojection error on the simulated ground truth.

    .venv/bin/python benchmarks/bench_render.py [--scenes 10] [--frames 60] [--no-deprojection]

Prints three figures:
- cold render: ray casting one greenhouse into colour, depth and labels at 640x480 (what a change of the
  world costs: a new scene, or a truss picked), median and p95 in ms and the rate it allows;
- frames: what `SimulatedD415.read` costs per frame once the scene is rendered (depth error model and colour
  noise), timed on a clock that does not pace the stream;
- deprojection: the pick point of every visible truss from its true pick pixel, through `pick_point` on a
  noisy frame, against the true pick point: median, p95 and max in mm.

The machine has 2 cores shared with whatever else runs: figures are noisy, the p95 first.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from harvestd.config import Config
from harvestd.vision.deproject import pick_point
from sim_drivers.d415 import SimulatedD415, d415_intrinsics
from sim_drivers.greenhouse import generate_greenhouse
from sim_drivers.render import CameraView, Scene


class _UnpacedClock:
    """A clock that jumps over every wait, so reads cost only their work."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += max(0.0, seconds)


def _stats(samples_ms: list[float]) -> str:
    a = np.array(samples_ms)
    return f"median {np.median(a):6.1f} ms  p95 {np.percentile(a, 95):6.1f} ms  ({1000.0 / np.median(a):5.1f} /s)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--no-deprojection", action="store_true")
    args = parser.parse_args()
    config = Config()
    view = CameraView.from_config(config.camera, d415_intrinsics(config.camera.width, config.camera.height))
    greenhouses = [generate_greenhouse(seed) for seed in range(args.scenes)]
    Scene(greenhouses[0], view).render()  # warm the per-intrinsics caches

    cold = []
    for greenhouse in greenhouses:
        start = time.perf_counter()
        Scene(greenhouse, view).render()
        cold.append((time.perf_counter() - start) * 1000.0)
    print(f"cold render 640x480, {args.scenes} scenes:  {_stats(cold)}")

    clock = _UnpacedClock()
    camera = SimulatedD415(greenhouses[0], config.camera, seed=0, clock=clock, sleep=clock.sleep)
    camera.connect()
    camera.read()
    frames = []
    for _ in range(args.frames):
        start = time.perf_counter()
        camera.read()
        frames.append((time.perf_counter() - start) * 1000.0)
    print(f"SimulatedD415.read, {args.frames} frames: {_stats(frames)}")

    if args.no_deprojection:
        return
    errors, misses = [], 0
    for seed, greenhouse in enumerate(greenhouses):
        camera = SimulatedD415(greenhouse, config.camera, seed=seed)
        camera.connect()
        frame = camera.read_latest(max_age=10.0)
        for label in camera.truth():
            if not label.pick_visible:
                continue
            result = pick_point(frame, label.pick_pixel, config.camera, config.environment)
            if result.point is None:
                misses += 1
                continue
            errors.append(float(np.linalg.norm(result.point - np.array(label.pick_point))) * 1000.0)
    e = np.array(errors)
    print(
        f"deprojection, {len(e)} visible pick points: median {np.median(e):.2f} mm  p95 {np.percentile(e, 95):.2f} mm"
        f"  max {e.max():.2f} mm  ({misses} without depth)"
    )


if __name__ == "__main__":
    main()
