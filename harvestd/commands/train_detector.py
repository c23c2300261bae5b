"""`harvestd train-detector [--frames N] [--epochs N] [--seed S] [-o FILE]`: train the detector on this CPU.

Renders N frames of simulated greenhouses (seeds S, S + 1, ...; two frames each: as generated and part
harvested) through the simulated D415, trains the network from scratch with augmentation, and writes
harvestd weights, after every epoch too, so an interrupted run leaves the latest weights behind, and at the
end their ONNX export beside them (`FILE` with `.onnx`, what the detector runs). The shipped weights were
made with `--seed 1000`; benchmarks use seeds below that.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import torch

from harvestd.commands.export_detector import export_weights
from harvestd.config import Config
from harvestd.drivers.training_frames import simulated_training_frames
from harvestd.errors import HarvestdError
from harvestd.vision.detector import SHIPPED_WEIGHTS
from harvestd.vision.labelled import TrainingClasses
from harvestd.vision.model_io import save_weights
from harvestd.vision.training import TrainingSettings, train_network
from harvestd.vision.yolo import YoloNet


def main(args: argparse.Namespace, config: Config) -> int:
    output = Path(args.output or SHIPPED_WEIGHTS)
    if not output.parent.is_dir():
        raise HarvestdError(f"-o {output}: the folder {output.parent} does not exist")
    TrainingClasses.from_config(config)  # fail on unusable class names before rendering anything
    cores = os.cpu_count() or 1
    workers = min(cores, (args.frames + 1) // 2)  # one greenhouse gives two frames
    torch.set_num_threads(cores)
    started = time.monotonic()
    _log(f"rendering {args.frames} frames from greenhouse seeds {args.seed} up, {workers} worker(s)")
    samples = simulated_training_frames(args.seed, args.frames, config, args.harder, workers=workers, log=_log)
    boxes = sum(len(s.boxes) for s in samples)
    _log(f"training on {len(samples)} frames, {boxes} boxes, {args.epochs} epochs")
    settings = TrainingSettings(epochs=args.epochs, seed=args.seed)
    recipe = recipe_of(args)

    def checkpoint(epoch: int, net: YoloNet) -> None:
        save_weights(net, output, config.detector.class_names, config.detector.input_size, recipe)

    net = train_network(samples, len(config.detector.class_names), settings, log=_log, on_epoch_end=checkpoint)
    save_weights(net, output, config.detector.class_names, config.detector.input_size, recipe)
    export_weights(output, output.with_suffix(".onnx"), config.detector.input_size)
    elapsed = time.monotonic() - started
    _log(f"wrote {output} ({output.stat().st_size / 1e6:.1f} MB) and its ONNX export in {elapsed:.0f} s")
    return 0


def _log(message: str) -> None:
    print(message, flush=True)


def recipe_of(args: argparse.Namespace) -> dict[str, object]:
    """The arguments that decide the weights, as stored with them."""
    return {"frames": args.frames, "epochs": args.epochs, "seed": args.seed, "harder": args.harder}
