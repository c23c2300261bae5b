"""The perception pipeline: one RGB-D frame -> the ripe pick points in the base frame, with their stems.

frame -> detections (`Detector`) -> pick points of ripe trusses -> 3-D pick point `P_d` (aligned depth, robust
median window, camera extrinsics) -> obstacle cloud around `P_d` -> stems (environment model of eq. 1-3).

Nothing here raises for what a camera can legitimately deliver: a frame with no detections, or a pick
point whose depth window holds no valid depth (the peduncle against the sky, a reflection), gives a result
that says so (`PerceptionResult.reason`, `SkippedPick.reason`), and the daemon moves on.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from harvestd.config import Config
from harvestd.drivers.camera import RgbdFrame
from harvestd.vision.deproject import obstacle_cloud, pick_point
from harvestd.vision.detector import Detection, Detector
from harvestd.vision.environment import EnvironmentModel, build_environment_model
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PickTarget:
    """A ripe truss's pick point in the base frame, with what the planner needs around it."""

    pixel: tuple[float, float]
    score: float
    point: tuple[float, float, float]
    cloud: FloatArray
    """The raw obstacle cloud (n, 3) around the pick point, base frame."""
    environment: EnvironmentModel | None
    """The filtered cloud and fitted stems; None when the pipeline ran without the environment model."""

    @property
    def stems(self) -> tuple[StemCurve, ...]:
        return self.environment.stems if self.environment is not None else ()


@dataclass(frozen=True)
class SkippedPick:
    """A detected ripe pick point that could not become a target, and why."""

    pixel: tuple[float, float]
    score: float
    reason: str


@dataclass(frozen=True)
class PerceptionResult:
    timestamp_ms: float
    """The frame's device timestamp."""
    detections: tuple[Detection, ...]
    targets: tuple[PickTarget, ...]
    """Best score first."""
    skipped: tuple[SkippedPick, ...]
    detect_time_s: float

    @property
    def reason(self) -> str | None:
        """Why there is no target, None when there is one."""
        if self.targets:
            return None
        if not self.detections:
            return "nothing detected"
        if not self.skipped:
            return "no pick point of a ripe truss detected"
        return "; ".join(sorted({s.reason for s in self.skipped}))


def perceive_frame(
    frame: RgbdFrame, detector: Detector, config: Config, *, with_stems: bool = True
) -> PerceptionResult:
    """Every ripe pick point of `frame` in the base frame, with its obstacle cloud and (`with_stems`) its stems."""
    started = time.perf_counter()
    detections = detector.detect(frame.color)
    detect_time = time.perf_counter() - started
    viewpoint = np.asarray(config.camera.base_from_camera_xyz, dtype=float)
    targets: list[PickTarget] = []
    skipped: list[SkippedPick] = []
    for pick in detector.ripe_pick_points(detections):
        located = pick_point(frame, pick.centre, config.camera, config.environment)
        if located.point is None:
            skipped.append(SkippedPick(pick.centre, pick.score, located.reason or "no 3-D point"))
            continue
        point = located.point
        cloud = obstacle_cloud(frame, point, config.camera, config.environment, exclude_truss=config.tool)
        environment = build_environment_model(cloud, point, config.environment, viewpoint) if with_stems else None
        targets.append(PickTarget(pick.centre, pick.score, _vec3(point), cloud, environment))
    return PerceptionResult(
        timestamp_ms=frame.timestamp_ms,
        detections=detections,
        targets=tuple(targets),
        skipped=tuple(skipped),
        detect_time_s=detect_time,
    )


def _vec3(point: FloatArray) -> tuple[float, float, float]:
    return float(point[0]), float(point[1]), float(point[2])
