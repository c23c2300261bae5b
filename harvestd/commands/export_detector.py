"""`harvestd export-detector [--weights FILE] [-o FILE]`: harvestd weights -> the ONNX model the detector runs.

Defaults: the shipped weights in, `truss_yolo.onnx` beside them out, which is how the shipped model is made.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from harvestd.config import Config
from harvestd.errors import HarvestdError
from harvestd.vision.detector import shipped_weights_path
from harvestd.vision.model_io import export_onnx, load_weights


def main(args: argparse.Namespace, config: Config) -> int:
    source = Path(args.weights) if args.weights else shipped_weights_path()
    output = Path(args.output) if args.output else source.with_suffix(".onnx")
    if not output.parent.is_dir():
        raise HarvestdError(f"-o {output}: the folder {output.parent} does not exist")
    export_weights(source, output, config.detector.input_size)
    print(f"wrote {output} ({output.stat().st_size / 1e6:.1f} MB) from {source}")
    return 0


def export_weights(source: Path, output: Path, input_size: int) -> None:
    """Export from the weight file itself (half precision as stored), so the export does not depend on
    whether the network was just trained or read back."""
    export_onnx(load_weights(source).net, output, input_size)
