"""Perception benchmark: the shipped detector and the pick-point pipeline on simulated scenes it never saw.

    .venv/bin/python benchmarks/bench_perception.py [--scenes 50] [--seed 1] [--latency-runs 200]

Scenes are greenhouses `seed .. seed + scenes - 1` (training uses seeds from 1000 up; keep the range
below that). Prints ripe-truss recall (goal >= 95 %), pick-point 3-D error median (goal <= 5 mm) and p95
(goal <= 10 mm), false positives, and the detector's median latency on one 640x480 frame with
`detector.threads` threads (goal <= 30 ms). Timings on a shared machine are noisy: run it alone.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # after the thread setting, which numpy reads at import

from harvestd.commands.perceive import perceive_scene
from harvestd.config import Config, load_config
from harvestd.vision.detector import Detector
from sim_drivers.d415 import SimulatedD415
from sim_drivers.greenhouse import generate_greenhouse

TRAINING_SEEDS_FROM = 1000


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=1, help="first scene seed")
    parser.add_argument("--latency-runs", type=int, default=200)
    parser.add_argument("--config", default=None)
    args = parser.parse_args(argv)
    if args.seed < TRAINING_SEEDS_FROM <= args.seed + args.scenes - 1:
        print(f"warning: seeds {args.seed}..{args.seed + args.scenes - 1} overlap the training seeds", file=sys.stderr)
    config = load_config(args.config)
    detector = Detector.from_config(config.detector)

    truths = detected = false_positives = 0
    errors: list[float] = []
    for seed in range(args.seed, args.seed + args.scenes):
        report = perceive_scene(seed, detector, config, with_stems=False)
        truths += len(report.truths)
        detected += len(report.matches)
        false_positives += len(report.false_positives)
        errors += [m.error_m for m in report.matches]
        print(
            f"seed {seed:5d}: {len(report.matches)}/{len(report.truths)} found, "
            f"{len(report.false_positives)} false, errors mm "
            + " ".join(f"{m.error_m * 1e3:.1f}" for m in report.matches),
            flush=True,
        )
    latency = detector_latency(detector, config, args.seed, args.latency_runs)

    mm = np.array(errors) * 1e3
    print()
    print(f"scenes                      {args.scenes} (seeds {args.seed}-{args.seed + args.scenes - 1})")
    print(
        f"ripe-truss recall           {detected}/{truths} = {100.0 * detected / max(truths, 1):.1f} %   (goal >= 95 %)"
    )
    if len(mm):
        print(f"pick-point error median     {np.median(mm):.2f} mm   (goal <= 5 mm)")
        print(f"pick-point error p95        {np.percentile(mm, 95):.2f} mm   (goal <= 10 mm)")
        print(f"pick-point error max        {mm.max():.2f} mm")
    print(f"false positives             {false_positives} in {args.scenes} scenes")
    print(
        f"detector latency 640x480    median {np.median(latency):.1f} ms, p95 {np.percentile(latency, 95):.1f} ms "
        f"({config.detector.threads} thread(s), {len(latency)} runs; goal median <= 30 ms)"
    )
    return 0


def detector_latency(detector: Detector, config: Config, seed: int, runs: int) -> np.ndarray:
    """Milliseconds of `Detector.detect` (letterbox, network, decoding, NMS) on one rendered 640x480 frame."""
    camera = SimulatedD415(generate_greenhouse(seed, config.scene.trusses, config), config.camera, seed)
    camera.connect()
    frame = camera.read(timeout=config.camera.frame_timeout_s)
    for _ in range(10):
        detector.detect(frame.color)
    times = []
    for _ in range(runs):
        started = time.perf_counter()
        detector.detect(frame.color)
        times.append((time.perf_counter() - started) * 1e3)
    return np.array(times)


if __name__ == "__main__":
    sys.exit(main())
