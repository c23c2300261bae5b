"""`harvestd perceive [--seed S] [--json]`: the detector and stem model on one simulated greenhouse frame.

Prints every detected ripe pick point in the base frame beside the scene's ground truth and the error in
millimetres. With `--json`, exactly one object:
`{"seed": S, "truths": [[x, y, z], ...], "detections": [{"pick_point": [x, y, z], "score": s}, ...]}`.

`truths` are the pick points of the ripe trusses the camera can see, by the rule of `visible_ripe_truths`.
A detection is matched to the nearest unmatched truth within `MATCH_RADIUS` (greedy, closest pairs first);
unmatched detections are false positives, unmatched truths are misses.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import SupportsFloat

import numpy as np
from numpy.typing import NDArray

from harvestd.config import Config
from harvestd.vision.detector import Detector
from harvestd.vision.perception import PerceptionResult, perceive_frame
from sim_drivers.cell import true_camera_config
from sim_drivers.d415 import SimulatedD415, TrussLabel
from sim_drivers.greenhouse import generate_greenhouse

FloatArray = NDArray[np.float64]

MATCH_RADIUS = 0.03  # m: a detection further than this from every truth is a false positive
MIN_VISIBLE_FRACTION = 0.3


@dataclass(frozen=True)
class Match:
    detection: int
    truth: int
    error_m: float


@dataclass(frozen=True)
class SceneReport:
    seed: int
    truths: FloatArray
    """(n, 3) pick points of the visible ripe trusses, base frame."""
    result: PerceptionResult
    matches: tuple[Match, ...]

    @property
    def false_positives(self) -> tuple[int, ...]:
        matched = {m.detection for m in self.matches}
        return tuple(i for i in range(len(self.result.targets)) if i not in matched)

    @property
    def missed(self) -> tuple[int, ...]:
        matched = {m.truth for m in self.matches}
        return tuple(i for i in range(len(self.truths)) if i not in matched)


def main(args: argparse.Namespace, config: Config) -> int:
    seed = config.scene.seed if args.seed is None else args.seed
    detector = Detector.from_config(config.detector)
    report = perceive_scene(seed, detector, config)
    if args.json:
        print(json.dumps(report_json(report)))
    else:
        print(format_report(report))
    return 0


def perceive_scene(seed: int, detector: Detector, config: Config, *, with_stems: bool = True) -> SceneReport:
    """Render greenhouse `seed` through the simulated D415, perceive it, match to the ground truth."""
    greenhouse = generate_greenhouse(seed, config.scene.trusses, config)
    camera = SimulatedD415(greenhouse, true_camera_config(config), seed)
    camera.connect()
    frame = camera.read(timeout=config.camera.frame_timeout_s)
    truths = visible_ripe_truths(camera.truth(), frame.intrinsics.width, frame.intrinsics.height)
    result = perceive_frame(frame, detector, config, with_stems=with_stems)
    detected = np.array([t.point for t in result.targets]).reshape(-1, 3)
    return SceneReport(seed, truths, result, match_points(detected, truths, MATCH_RADIUS))


def visible_ripe_truths(labels: Sequence[TrussLabel], width: int, height: int) -> FloatArray:
    """Pick points (n, 3) of the ripe trusses the camera can see: the peduncle itself shows at the pick pixel
    (inside the image) and at least `MIN_VISIBLE_FRACTION` of the truss is in view and unoccluded, so there
    is both a cutting point and a ripe truss around it to detect."""
    points = [
        label.pick_point
        for label in labels
        if label.ripe
        and label.pick_visible
        and label.visible_fraction >= MIN_VISIBLE_FRACTION
        and -0.5 <= label.pick_pixel[0] < width - 0.5
        and -0.5 <= label.pick_pixel[1] < height - 0.5
    ]
    return np.array(points, dtype=float).reshape(-1, 3)


def match_points(detected: FloatArray, truths: FloatArray, radius: float) -> tuple[Match, ...]:
    """Greedy one-to-one matching, closest pairs first, within `radius`."""
    if len(detected) == 0 or len(truths) == 0:
        return ()
    distance = np.linalg.norm(detected[:, None, :] - truths[None, :, :], axis=2)
    matches: list[Match] = []
    used_d: set[int] = set()
    used_t: set[int] = set()
    for flat in np.argsort(distance, axis=None):
        d, t = divmod(int(flat), distance.shape[1])
        if distance[d, t] > radius:
            break
        if d not in used_d and t not in used_t:
            matches.append(Match(d, t, float(distance[d, t])))
            used_d.add(d)
            used_t.add(t)
    return tuple(matches)


def report_json(report: SceneReport) -> dict[str, object]:
    return {
        "seed": report.seed,
        "truths": [_rounded(p) for p in report.truths],
        "detections": [{"pick_point": _rounded(t.point), "score": round(t.score, 4)} for t in report.result.targets],
    }


def format_report(report: SceneReport) -> str:
    result = report.result
    lines = [
        f"seed {report.seed}: {len(report.truths)} visible ripe truss(es), {len(result.targets)} pick point(s) "
        f"detected, detector {result.detect_time_s * 1e3:.1f} ms"
    ]
    by_detection = {m.detection: m for m in report.matches}
    header = f"  {'detected pick point (m)':<28} {'score':>5}  {'truth (m)':<28} {'error mm':>8}  stems"
    lines.append(header)
    for i, target in enumerate(result.targets):
        match = by_detection.get(i)
        truth = _xyz(report.truths[match.truth]) if match else "(false positive)"
        error = f"{match.error_m * 1e3:8.1f}" if match else f"{'-':>8}"
        lines.append(f"  {_xyz(target.point):<28} {target.score:5.2f}  {truth:<28} {error}  {len(target.stems)}")
    for t in report.missed:
        lines.append(f"  {'(missed)':<28} {'':>5}  {_xyz(report.truths[t]):<28} {'-':>8}")
    for skipped in result.skipped:
        lines.append(f"  pick pixel ({skipped.pixel[0]:.0f}, {skipped.pixel[1]:.0f}) skipped: {skipped.reason}")
    if report.matches:
        errors = np.array([m.error_m for m in report.matches]) * 1e3
        lines.append(f"  error: median {np.median(errors):.1f} mm, max {errors.max():.1f} mm")
    return "\n".join(lines)


def _xyz(p: Iterable[SupportsFloat]) -> str:
    x, y, z = (float(v) for v in p)
    return f"({x:+.3f}, {y:+.3f}, {z:+.3f})"


def _rounded(p: Iterable[SupportsFloat]) -> list[float]:
    return [round(float(v), 5) for v in p]
