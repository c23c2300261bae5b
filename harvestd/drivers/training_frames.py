"""The source of the detector's training frames: the simulated D415's labelled greenhouses.

The one place training reaches the simulator; `harvestd.vision.training` itself takes labelled images.
"""

from __future__ import annotations

from collections.abc import Callable

from harvestd.config import Config
from harvestd.vision.labelled import LabelledImage
from sim_drivers.training_set import render_training_set


def simulated_training_frames(
    first_seed: int,
    frames: int,
    config: Config,
    harder_share: float = 0.0,
    workers: int = 1,
    log: Callable[[str], None] | None = None,
) -> list[LabelledImage]:
    """`frames` letterboxed labelled frames of greenhouses `first_seed`, `first_seed + 1`, ..., a share
    `harder_share` of them made harder (occluding leaves, crowding, light, trusses at the frame's edge)."""
    return render_training_set(first_seed, frames, config, harder_share, workers, log)
