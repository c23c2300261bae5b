"""Perception benchmark: detector quality on simulated scenes it never saw, and its latency per runtime.

    .venv/bin/python benchmarks/bench_perception.py [--scenes 50] [--seed 1] [--latency-runs 300]
        [--weights FILE] [--skip-quality] [--skip-latency]

Quality: greenhouses `seed .. seed + scenes - 1` (training uses seeds from 1000 up; keep the range below
that) through the configured detector or `--weights`: ripe-truss recall, false pick points a scene and the
pick-point 3-D error (median, p95, max), beside issue 15's goals. Latency: `Detector.detect` (letterbox,
network, decoding, NMS) on one 640x480 frame with `detector.threads` threads, for the shipped harvestd
weights run by torch and their ONNX export run by onnxruntime and by OpenCV's DNN module, taken in turns so
that a busy machine slows each alike; the host's steal over the runs is printed beside them.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections.abc import Callable

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # after the thread setting, which numpy reads at import
import numpy as np
from numpy.typing import NDArray

from harvestd.benchmarking.machine import CpuWatch
from harvestd.commands.perceive import perceive_scene
from harvestd.config import Config, load_config
from harvestd.vision.detector import Detector, shipped_model_path, shipped_weights_path
from harvestd.vision.raw_model import to_nchw
from sim_drivers.d415 import SimulatedD415
from sim_drivers.greenhouse import generate_greenhouse

TRAINING_SEEDS_FROM = 1000


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=1, help="first scene seed")
    parser.add_argument("--latency-runs", type=int, default=300)
    parser.add_argument("--weights", default=None, help="the detector to judge (default: detector.weights)")
    parser.add_argument("--skip-quality", action="store_true")
    parser.add_argument("--skip-latency", action="store_true")
    parser.add_argument("--config", default=None)
    args = parser.parse_args(argv)
    if args.seed < TRAINING_SEEDS_FROM <= args.seed + args.scenes - 1:
        print(f"warning: seeds {args.seed}..{args.seed + args.scenes - 1} overlap the training seeds", file=sys.stderr)
    config = load_config(args.config)
    if args.weights:
        config = dataclasses.replace(config, detector=dataclasses.replace(config.detector, weights=args.weights))
    if not args.skip_quality:
        quality(Detector.from_config(config.detector), config, args.seed, args.scenes)
    if not args.skip_latency:
        latency(config, args.seed, args.latency_runs)
    return 0


def quality(detector: Detector, config: Config, first_seed: int, scenes: int) -> None:
    truths = detected = false_positives = 0
    errors: list[float] = []
    for seed in range(first_seed, first_seed + scenes):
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
    mm = np.array(errors) * 1e3
    print()
    print(f"detector                    {detector.source}")
    print(f"scenes                      {scenes} (seeds {first_seed}-{first_seed + scenes - 1})")
    print(
        f"ripe-truss recall           {detected}/{truths} = {100.0 * detected / max(truths, 1):.1f} %   (goal >= 98 %)"
    )
    print(f"false pick points a scene   {false_positives / scenes:.3f} ({false_positives} in all)   (goal <= 0.05)")
    if len(mm):
        print(f"pick-point error median     {np.median(mm):.2f} mm   (goal <= 1.5 mm)")
        print(f"pick-point error p95        {np.percentile(mm, 95):.2f} mm   (goal <= 4 mm)")
        print(f"pick-point error max        {mm.max():.2f} mm   (goal <= 8 mm)")
    print()


def latency(config: Config, seed: int, runs: int) -> None:
    """Each runtime's `detect` on the same frame, one call of each in turn, after a warm-up."""
    camera = SimulatedD415(generate_greenhouse(seed, config.scene.trusses, config), config.camera, seed)
    camera.connect()
    image = camera.read(timeout=config.camera.frame_timeout_s).color
    torch_config = dataclasses.replace(config.detector, weights=str(shipped_weights_path()), format="harvestd")
    onnx_config = dataclasses.replace(config.detector, weights=str(shipped_model_path()), format="onnx")
    threads = config.detector.threads
    detectors = {
        "torch (harvestd .pt)": Detector.from_config(torch_config),
        "onnxruntime (.onnx)": Detector.from_config(onnx_config),
        "OpenCV DNN (.onnx)": Detector(opencv_model(str(shipped_model_path()), threads), onnx_config, "OpenCV"),
    }
    times: dict[str, list[float]] = {name: [] for name in detectors}
    for _ in range(10):
        for detector in detectors.values():
            detector.detect(image)
    watch = CpuWatch.started()
    for _ in range(runs):
        for name, detector in detectors.items():
            started = time.perf_counter()
            detector.detect(image)
            times[name].append((time.perf_counter() - started) * 1e3)
    steal = watch.steal()
    print(f"detector latency, 640x480 frame, {config.detector.threads} thread(s), {runs} runs each, in turns:")
    for name, ms in times.items():
        print(f"  {name:22s} median {np.median(ms):5.1f} ms   p95 {np.percentile(ms, 95):5.1f} ms")
    print(f"  host steal meanwhile   {100.0 * steal:.1f} %   (goal: median <= 5 ms, p95 <= 8 ms)")
    print(f"  load average           {' '.join(f'{v:.2f}' for v in os.getloadavg())} on {os.cpu_count()} cores")


def opencv_model(path: str, threads: int) -> Callable[[NDArray[np.uint8]], NDArray[np.float32]]:
    """The ONNX model through OpenCV's DNN module: the other runtime issue 15 names, for comparison only."""
    cv2.setNumThreads(threads)
    net = cv2.dnn.readNetFromONNX(path)

    def run(image: NDArray[np.uint8]) -> NDArray[np.float32]:
        net.setInput(to_nchw(image))
        return np.asarray(net.forward(), dtype=np.float32)

    return run


if __name__ == "__main__":
    sys.exit(main())
