"""The trusses seen in a frame, so their fruits can be taken out of a target's obstacle cloud.

The planner's obstacles are the stems (the paper's environment model). The fruits of a neighbouring truss
in the crop box around a target are no stem, but the environment model cannot tell: a few dozen fruit
points make a short, thick cluster that becomes a "thick tube", and a tube goes on along its end tangents
beyond the points it was fitted to, straight through the target's own truss (`W_C` then refuses every
sub-space) or across the way in. The obstacle cloud already leaves out the target's own truss (the tool's
truss envelope under its pick point); `without_hanging_trusses` does the same for every other truss seen.

A point is taken out only when both views agree: it lies in the envelope under a detected pick point (the
tool's `truss_radius` around the vertical, from just above it to `truss_bottom` below) and it projects
into the box of the truss that pick point belongs to. A stem cannot pass there without touching that truss,
which a hanging truss does not do.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from harvestd.config import Config, ToolConfig
from harvestd.drivers.camera import CameraIntrinsics, RgbdFrame
from harvestd.vision.deproject import base_from_camera, pick_point, project_points

if TYPE_CHECKING:  # the detector module loads torch, which the daemon's process does not need
    from harvestd.vision.detector import Detection

FloatArray = NDArray[np.float64]
BOX_MARGIN = 0.1  # a truss box grown by this fraction on every side (as the detector assigns pick points)
ENVELOPE_TOP = 0.01  # the envelope starts this far above the pick point (the peduncle's knuckle)


@dataclass(frozen=True)
class HangingTruss:
    """A truss seen in a frame: its pick point (base frame) and its box (image pixels, grown by `BOX_MARGIN`)."""

    pick_point: FloatArray
    box: tuple[float, float, float, float]


def hanging_trusses(frame: RgbdFrame, detections: Sequence[Detection], config: Config) -> list[HangingTruss]:
    """Every truss, ripe or not, whose pick point is detected in its box and has a depth."""
    pick_class = config.detector.pick_point_class
    boxes = [d for d in detections if d.class_name != pick_class]
    found = []
    for point in (d for d in detections if d.class_name == pick_class):
        holders = [b for b in boxes if b.contains(point.centre, margin=BOX_MARGIN)]
        if not holders:
            continue
        owner = min(holders, key=lambda b: abs(b.box[1] - point.centre[1]))  # as `Detector.ripe_pick_points`
        located = pick_point(frame, point.centre, config.camera, config.environment)
        if located.point is not None:
            found.append(HangingTruss(np.asarray(located.point, dtype=float), _grown(owner.box)))
    return found


def without_hanging_trusses(
    cloud: FloatArray,
    trusses: Sequence[HangingTruss],
    intrinsics: CameraIntrinsics,
    config: Config,
) -> FloatArray:
    """`cloud` (n, 3, base frame) without the points of the trusses hanging under `trusses`' pick points."""
    if not trusses or not len(cloud):
        return cloud
    T = base_from_camera(config.camera)
    pixels = project_points(intrinsics, (cloud - T[:3, 3]) @ T[:3, :3])
    fruit = np.zeros(len(cloud), dtype=bool)
    for truss in trusses:
        x0, y0, x1, y1 = truss.box
        in_box = (pixels[:, 0] >= x0) & (pixels[:, 0] <= x1) & (pixels[:, 1] >= y0) & (pixels[:, 1] <= y1)
        fruit |= in_box & _in_envelope(cloud, truss.pick_point, config.tool)
    return cloud[~fruit]


def _in_envelope(points: FloatArray, pick: FloatArray, tool: ToolConfig) -> NDArray[np.bool_]:
    offset = points - pick
    return (
        (np.hypot(offset[:, 0], offset[:, 1]) < tool.truss_radius)
        & (offset[:, 2] < ENVELOPE_TOP)
        & (offset[:, 2] > -tool.truss_bottom)
    )


def _grown(box: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    x0, y0, x1, y1 = box
    mx, my = BOX_MARGIN * (x1 - x0), BOX_MARGIN * (y1 - y0)
    return x0 - mx, y0 - my, x1 + mx, y1 + my
