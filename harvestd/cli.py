"""The `harvestd` command line (`docs/interfaces.md`).

Arguments are declared here, in one place, because they are the external interface. Each command's
work lives in `harvestd/commands/<name>.py` as `main(args, config) -> int`, imported only when that
command runs, so that `harvestd --help` does not load torch. Errors a user can cause (`HarvestdError`) print one line to
stderr and exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from harvestd.config import is_key_chunk, load_config
from harvestd.errors import HarvestdError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="harvestd", description="Tomato-truss harvesting robot daemon and tools.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--config", metavar="FILE", help="configuration file (TOML); defaults apply to missing keys")
        return p

    run = command("run", "run the harvesting daemon")
    run.add_argument("--sim", action="store_true", help="simulated controller and camera on a seeded greenhouse")
    run.add_argument("--bunches", type=_non_negative_int, metavar="N", help="stop after N trusses (with --sim)")
    run.add_argument("--record", metavar="FILE.mcap", help="write an MCAP recording (overrides record.path)")
    run.add_argument("--seed", type=_non_negative_int, metavar="S", help="greenhouse seed (overrides scene.seed)")

    plan = command("plan", "plan one pick offline from a scene file")
    plan.add_argument("scene", metavar="SCENE.json")
    plan.add_argument("-o", "--output", metavar="PLAN.json", help="write the plan here instead of standard output")
    plan.add_argument("--planner", choices=("ops", "rrtconnect", "aorrtc", "prmstar"), default="ops")

    perceive = command("perceive", "detect pick points in a simulated greenhouse frame")
    perceive.add_argument("--seed", type=_non_negative_int, default=None, metavar="S")
    perceive.add_argument("--json", action="store_true", help="print one JSON object")

    calibrate = command("calibrate", "the camera's extrinsics by hand-eye calibration with a ChArUco board")
    calibrate.add_argument(
        "--sim", action="store_true", help="simulated controller and camera, the board in the simulated cell"
    )
    calibrate.add_argument("--json", action="store_true", help="print one JSON object")
    calibrate.add_argument(
        "-o",
        "--output",
        default="camera-calibration.toml",
        metavar="FILE",
        help="where the configuration fragment goes (default: camera-calibration.toml)",
    )

    bench = command("bench", "the paper's Table 1 on simulated scene families, judged against their truth")
    bench.add_argument("--scenes", type=_positive_int, default=50, metavar="N")
    bench.add_argument("--seed", type=_non_negative_int, default=0, metavar="S")
    bench.add_argument(
        "--planners", default="ops,rrtconnect,aorrtc,prmstar", metavar="LIST", help="comma-separated planners to run"
    )
    bench.add_argument("--out", default="bench-results", metavar="DIR", help="where the CSV and PNG go")
    bench.add_argument(
        "--workers", type=_positive_int, default=2, metavar="N", help="worker processes for the truth and the baselines"
    )
    bench.add_argument(
        "--truth-cache",
        default=None,
        metavar="DIR",
        help="where the truth's verdicts are kept (default: $XDG_CACHE_HOME/harvestd/truth); 'none': nowhere",
    )

    sim_arm = command("sim-arm", "the simulated AUBO ARCS controller alone")
    sim_arm.add_argument("--host", default="127.0.0.1")
    sim_arm.add_argument("--port", type=_port_or_any, default=30004, help="0: any free port")
    sim_arm.add_argument(
        "--world",
        type=_non_negative_int,
        default=None,
        metavar="SEED",
        help="the greenhouse of SEED on its tool outputs",
    )
    sim_arm.add_argument("--parent", type=_positive_int, default=None, metavar="PID", help="exit when PID exits")

    monitor = command("monitor", "print live telemetry from zenoh")
    monitor.add_argument(
        "--robot", type=_robot_id, default=None, metavar="ID", help="robot_id to watch (default from config)"
    )
    monitor.add_argument(
        "--count",
        type=_non_negative_int,
        default=0,
        metavar="N",
        help="exit after N state lines (0: run until interrupted)",
    )

    train = command("train-detector", "train the pick-point detector on simulated frames")
    train.add_argument("--frames", type=_positive_int, default=600, metavar="N", help="training frames to render")
    train.add_argument("--epochs", type=_positive_int, default=30, metavar="N")
    train.add_argument("--seed", type=_non_negative_int, default=1000, metavar="S", help="first training scene seed")
    train.add_argument("--harder", type=_share, default=0.0, metavar="F", help="share of greenhouses made harder (0-1)")
    train.add_argument("-o", "--output", default=None, metavar="FILE", help="where the weights go")

    export = command("export-detector", "export detector weights to the ONNX model the detector runs")
    export.add_argument("--weights", default=None, metavar="FILE", help="harvestd weights (default: the shipped)")
    export.add_argument("-o", "--output", default=None, metavar="FILE", help="default: beside the weights, .onnx")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = load_config(args.config)
        module = importlib.import_module(f"harvestd.commands.{args.command.replace('-', '_')}")
        return int(module.main(args, config) or 0)
    except HarvestdError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text}")
    return value


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text}")
    return value


def _share(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a share 0-1, got {text}")
    return value


def _robot_id(text: str) -> str:
    if not is_key_chunk(text):
        raise argparse.ArgumentTypeError(
            f"expected a robot_id: printable, no spaces, '/', '*', '$', '?' or '#', got {text!r}"
        )
    return text


def _port_or_any(text: str) -> int:
    return 0 if text.strip() == "0" else _port(text)


def _port(text: str) -> int:
    value = int(text)
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port 1-65535, got {text}")
    return value
