"""Labelled images, what the detector trains on: RGB frames with class-indexed boxes, from any source.

The simulated D415's training set (`sim_drivers/training_set.py`) makes them; real photos with their
annotations would be the same type.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from harvestd.config import Config
from harvestd.errors import HarvestdError
from harvestd.vision.boxes import Letterbox

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TrainingClasses:
    """Indices in `detector.class_names` of the three classes training labels: ripe truss, unripe truss,
    pick point."""

    ripe: int
    unripe: int
    pick_point: int

    @classmethod
    def from_config(cls, config: Config) -> TrainingClasses:
        detector = config.detector
        names = detector.class_names
        others = [n for n in names if n not in (detector.ripe_class, detector.pick_point_class)]
        if len(names) != 3 or len(others) != 1:
            raise HarvestdError(
                "detector.class_names: training needs exactly three classes: "
                f"detector.ripe_class, one class for unripe trusses and detector.pick_point_class, got {list(names)}"
            )
        return cls(names.index(detector.ripe_class), names.index(others[0]), names.index(detector.pick_point_class))


@dataclass(frozen=True)
class LabelledImage:
    image: NDArray[np.uint8]
    """H x W x 3 RGB."""
    boxes: FloatArray
    """(n, 4) x0, y0, x1, y1 in pixels (pixel centres at integers)."""
    classes: IntArray
    """(n,) class indices."""


def letterbox_sample(sample: LabelledImage, input_size: int) -> LabelledImage:
    """Resize as the detector does (no padding kept: the augmentation places the image on its canvas)."""
    height, width = sample.image.shape[:2]
    letterbox = Letterbox.fit(width, height, input_size)
    resized = letterbox.apply(sample.image)[
        letterbox.pad_y : letterbox.pad_y + letterbox.resized_size[1],
        letterbox.pad_x : letterbox.pad_x + letterbox.resized_size[0],
    ]
    boxes = letterbox.to_input(sample.boxes) - [letterbox.pad_x, letterbox.pad_y] * 2
    return LabelledImage(np.ascontiguousarray(resized), boxes, sample.classes)
