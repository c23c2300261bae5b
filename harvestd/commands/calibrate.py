"""`harvestd calibrate [--sim] [--json] [-o FILE]`: the camera's extrinsics by hand-eye calibration.

The arm (`arm.*`) is driven through poses that show the camera (`camera.*`) the ChArUco board of
`[calibration]`, held by the gripper or fixed in the cell as `calibration.setup` says (`harvestd.calibration`,
`docs/calibration.md`); the result is written to FILE (default `camera-calibration.toml`) as a configuration
fragment, and each pose's residual is printed. `--sim` (the same as `arm.driver = "sim"`, `camera.driver =
"sim"` and `sim.board = true`): the simulated controller in a process of its own, as `run --sim` starts it,
and the simulated D415 looking at the simulated cell with the board in it; with a simulated camera the
result is also compared with the simulated truth (`sim_drivers.cell`). `--json`: one JSON object on standard
output (`docs/interfaces.md`), the progress lines on standard error.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import sys
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from harvestd.calibration.fragment import FragmentFile, board_keys, camera_keys, fragment_text
from harvestd.calibration.procedure import CalibrationRun, run_calibration
from harvestd.commands.run import simulator_process
from harvestd.config import Config
from harvestd.drivers.cameras import open_camera
from sim_drivers.cell import true_mounts

Say = Callable[[str], None]


def main(args: argparse.Namespace, config: Config) -> int:
    if args.sim:
        config = config.with_sim()
        config = dataclasses.replace(config, sim=dataclasses.replace(config.sim, board=True))
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    say: Say = _to(sys.stderr) if args.json else _to(sys.stdout)
    output = FragmentFile(args.output)
    try:
        with controller(config, args.config, say) as config:
            camera = open_camera(config)
            try:
                run = asyncio.run(run_calibration(config, camera, say))
            finally:
                camera.disconnect()
        output.commit(fragment_text(run.result, run.planned, config))
    except BaseException:
        output.discard()
        raise
    report = run_report(run, config, str(output.path))
    if args.json:
        print(json.dumps(report), flush=True)
    else:
        print("\n".join(report_lines(report)), flush=True)
    return 0


@contextlib.contextmanager
def controller(config: Config, config_file: str | None, say: Say) -> Iterator[Config]:
    """The configuration to calibrate with: as given, or pointing at a simulated controller started here."""
    if config.arm.driver != "sim":
        say(f"controller {config.arm.host}:{config.arm.port}")
        yield config
        return
    with simulator_process(config, config_file) as (host, port):
        say(f"controller {host}:{port} (simulated)")
        yield dataclasses.replace(config, arm=dataclasses.replace(config.arm, host=host, port=port))


def run_report(run: CalibrationRun, config: Config, output: str) -> dict[str, Any]:
    """What `--json` prints: the result, the views, and with a simulated camera its error against the truth."""
    result = run.result
    report: dict[str, Any] = {
        "setup": result.mounts.setup,
        "camera": camera_keys(result, config),
        "board": board_keys(result, config),
        "poses": run.planned,
        "visited": run.visited,
        "views": len(result.residuals),
        "residuals": [
            {
                "pose": r.pose,
                "corners": r.corners,
                "translation_mm": round(r.translation_mm, 3),
                "rotation_deg": round(r.rotation_deg, 4),
                "reprojection_px": round(r.reprojection_px, 3),
            }
            for r in result.residuals
        ],
        "skipped": [{"pose": s.pose, "reason": s.reason} for s in run.skipped],
        "rotation_spread_deg": [round(v, 2) for v in result.rotation_spread_deg],
        "output": output,
    }
    if config.camera.driver == "sim":
        truth, found = true_mounts(config).camera, result.mounts.camera
        turn = Rotation.from_matrix(truth[:3, :3].T @ found[:3, :3]).magnitude()
        report["translation_error_mm"] = round(float(np.linalg.norm(found[:3, 3] - truth[:3, 3])) * 1e3, 3)
        report["rotation_error_deg"] = round(math.degrees(float(turn)), 4)
    return report


def report_lines(report: dict[str, Any]) -> list[str]:
    lines = [f"  {'pose':>4} {'corners':>7} {'residual mm':>11} {'deg':>7} {'px':>6}"]
    for r in report["residuals"]:
        lines.append(
            f"  {r['pose']:>4} {r['corners']:>7} {r['translation_mm']:>11.2f} {r['rotation_deg']:>7.3f} "
            f"{r['reprojection_px']:>6.2f}"
        )
    for s in report["skipped"]:
        lines.append(f"  {s['pose']:>4} skipped: {s['reason']}")
    spread = "/".join(f"{v:.0f}" for v in report["rotation_spread_deg"])
    lines.append(
        f"{report['views']} views of {report['visited']} poses, the board turned {spread} deg (RMS) about its axes"
    )
    lines.append(f"{report['setup']}: " + ", ".join(f"{k} = {v}" for k, v in report["camera"].items()))
    if "translation_error_mm" in report:
        error_mm, error_deg = report["translation_error_mm"], report["rotation_error_deg"]
        lines.append(f"against the simulated truth: {error_mm:.2f} mm, {error_deg:.3f} deg")
    lines.append(f"written to {report['output']}")
    return lines


def _to(stream: Any) -> Say:
    def say(line: str) -> None:
        print(line, file=stream, flush=True)

    return say
