"""The detector's training set, rendered by the simulated D415: labelled images of seeded greenhouses.

Each greenhouse gives two frames: as generated (or made harder, for a share of the seeds), and with some
trusses already picked (what the camera sees mid-harvest, with pick points that were hidden now in view).
Frames are letterboxed here, as the detector resizes them, so that a training set stays small in memory.
"""

from __future__ import annotations

import functools
import multiprocessing
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from harvestd.config import Config
from harvestd.drivers.camera import RgbdFrame
from harvestd.vision.labelled import LabelledImage, TrainingClasses, letterbox_sample
from sim_drivers.d415 import SimulatedD415, TrussLabel
from sim_drivers.greenhouse import generate_greenhouse
from sim_drivers.harder_greenhouses import harder_greenhouse

PICK_BOX_M = 0.025  # side of the pick-point box at the peduncle's range
MIN_TRUSS_PIXELS = 40  # a truss showing fewer pixels is too little to learn from (nor to be asked of the net)


def pick_box_side_px(depth_m: float, focal_px: float) -> float:
    """The pick-point box: `PICK_BOX_M` across at the peduncle's range, so its size tells the network nothing
    the image does not, and NMS keeps neighbouring trusses' pick points apart."""
    return PICK_BOX_M * focal_px / max(depth_m, 0.05)


def labelled_frame(frame: RgbdFrame, labels: Sequence[TrussLabel], class_names: TrainingClasses) -> LabelledImage:
    """Boxes of one simulated frame: every truss with enough visible pixels (its class by ripeness), and a
    pick-point box centred on the pick pixel wherever the peduncle itself shows there."""
    boxes: list[tuple[float, ...]] = []
    classes: list[int] = []
    for label in labels:
        if label.box is None or label.visible_pixels < MIN_TRUSS_PIXELS:
            continue
        boxes.append(label.box)
        classes.append(class_names.ripe if label.ripe else class_names.unripe)
        if label.pick_visible:
            u, v = label.pick_pixel
            half = pick_box_side_px(label.pick_point_camera[2], frame.intrinsics.fx) / 2.0
            boxes.append((u - half, v - half, u + half, v + half))
            classes.append(class_names.pick_point)
    return LabelledImage(frame.color, np.array(boxes, dtype=float).reshape(-1, 4), np.array(classes, dtype=np.int64))


def greenhouse_samples(
    seed: int, config: Config, class_names: TrainingClasses, harder_share: float = 0.0
) -> list[LabelledImage]:
    """The two letterboxed training frames of greenhouse `seed`, made harder (`harder_greenhouses`) for a
    share `harder_share` of the seeds."""
    rng = np.random.default_rng(seed)
    if np.random.default_rng([seed, 1]).random() < harder_share:  # its own stream: rng's draws stay the same
        greenhouse, camera_config = harder_greenhouse(seed, config)
    else:
        greenhouse, camera_config = generate_greenhouse(seed, config.scene.trusses, config), config.camera
    camera = SimulatedD415(greenhouse, camera_config, seed)
    camera.connect()
    samples = [_capture_sample(camera, class_names, config)]
    present = [i for i, _ in greenhouse.present()]
    for index in rng.choice(present, size=int(rng.integers(1, len(present))), replace=False):
        camera.remove_truss(int(index))
    samples.append(_capture_sample(camera, class_names, config))
    camera.disconnect()
    return samples


def _capture_sample(camera: SimulatedD415, class_names: TrainingClasses, config: Config) -> LabelledImage:
    frame = camera.read(timeout=1.0)
    return letterbox_sample(labelled_frame(frame, camera.truth(), class_names), config.detector.input_size)


def render_training_set(
    first_seed: int,
    frames: int,
    config: Config,
    harder_share: float = 0.0,
    workers: int = 1,
    log: Callable[[str], None] | None = None,
) -> list[LabelledImage]:
    """`frames` letterboxed frames from greenhouses `first_seed`, `first_seed + 1`, ..., two per greenhouse."""
    class_names = TrainingClasses.from_config(config)
    seeds = range(first_seed, first_seed + (frames + 1) // 2)
    render = functools.partial(greenhouse_samples, config=config, class_names=class_names, harder_share=harder_share)
    samples: list[LabelledImage] = []
    started = time.monotonic()
    if workers <= 1:
        batches: Iterable[list[LabelledImage]] = map(render, seeds)
        samples = _collect(batches, frames, started, log)
    else:
        context = multiprocessing.get_context("spawn")  # the trainer's torch threads do not survive a fork
        with ProcessPoolExecutor(workers, mp_context=context) as pool:
            samples = _collect(pool.map(render, seeds, chunksize=4), frames, started, log)
    return samples[:frames]


def _collect(
    batches: Iterable[list[LabelledImage]], frames: int, started: float, log: Callable[[str], None] | None
) -> list[LabelledImage]:
    samples: list[LabelledImage] = []
    for batch in batches:
        samples += batch
        if log and len(samples) % 100 < len(batch):
            log(f"rendered {min(len(samples), frames)}/{frames} frames ({time.monotonic() - started:.0f} s)")
    return samples
