"""Reading and writing detector weights: the harvestd format and TorchScript; exporting to ONNX.

The harvestd format is a `torch.save` dictionary (read back with `weights_only=True`, so a weight file
cannot run code): `{"format": "harvestd-yolo", "version": 1, "arch": {...}, "class_names": [...],
"input_size": S, "state_dict": {...}, "recipe": {...}}`, the recipe being the `train-detector` arguments
that made the weights (empty when unknown). TorchScript and ONNX files are the network *with* its grid
decoding (`YoloExport`), emitting the exported-YOLO layout `[1, N, 5 + C]` that `detector.parse_output`
reads, the same as a user's YOLOv5-style export.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import torch

from harvestd.errors import HarvestdError
from harvestd.vision.raw_model import error_summary, require_file
from harvestd.vision.yolo import YoloArch, YoloExport, YoloNet, fuse_batchnorm

FORMAT_TAG = "harvestd-yolo"
FORMAT_VERSION = 1
ONNX_OPSET = 13


@dataclass(frozen=True)
class HarvestdWeights:
    net: YoloNet
    class_names: tuple[str, ...]
    input_size: int
    recipe: dict[str, object]


def save_weights(
    net: YoloNet, path: str | Path, class_names: tuple[str, ...], input_size: int, recipe: dict[str, object]
) -> None:
    # Half precision halves the file; the network is evaluated in float32 after loading.
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in net.state_dict().items()}
    torch.save(
        {
            "format": FORMAT_TAG,
            "version": FORMAT_VERSION,
            "arch": net.arch.to_json(),
            "class_names": list(class_names),
            "input_size": int(input_size),
            "state_dict": state,
            "recipe": dict(recipe),
        },
        Path(path),
    )


def load_weights(path: str | Path) -> HarvestdWeights:
    """A harvestd weight file -> the network in eval mode; any problem is a `HarvestdError` naming the file."""
    path = Path(path)
    require_file(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types (pickle, zip, runtime) for a corrupt file
        raise HarvestdError(
            f"detector weights {path}: not a readable harvestd weight file ({error_summary(exc)})"
        ) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT_TAG:
        raise HarvestdError(f"detector weights {path}: not a harvestd weight file (no '{FORMAT_TAG}' tag)")
    if data.get("version") != FORMAT_VERSION:
        raise HarvestdError(f"detector weights {path}: unsupported version {data.get('version')!r}")
    try:
        class_names = tuple(str(c) for c in data["class_names"])
        net = YoloNet(len(class_names), YoloArch.from_json(data["arch"]))
        net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in data["state_dict"].items()})
        input_size = int(data["input_size"])
        recipe = dict(data.get("recipe", {}))
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise HarvestdError(f"detector weights {path}: malformed harvestd weight file ({error_summary(exc)})") from None
    return HarvestdWeights(net=net.eval(), class_names=class_names, input_size=input_size, recipe=recipe)


def load_torchscript(path: str | Path) -> torch.jit.ScriptModule:
    path = Path(path)
    require_file(path)
    try:
        with _quiet_torchscript_deprecation():
            return torch.jit.load(str(path), map_location="cpu").eval()
    except Exception as exc:  # torch.jit.load raises RuntimeError or ValueError, with C++ detail
        raise HarvestdError(
            f"detector weights {path}: not a readable TorchScript model ({error_summary(exc)})"
        ) from None


def export_torchscript(net: YoloNet, path: str | Path, input_size: int) -> None:
    """Trace the network with its decoding for a fixed input size."""
    module = YoloExport(net.eval(), input_size).eval()
    example = torch.zeros(1, 3, input_size, input_size)
    with torch.no_grad(), _quiet_torchscript_deprecation():
        traced = torch.jit.trace(module, example)
    traced.save(str(path))


def export_onnx(net: YoloNet, path: str | Path, input_size: int) -> None:
    """Export the BatchNorm-fused network through torch's TorchScript-based exporter (opset 13, which
    onnxruntime and OpenCV's DNN module both read)."""
    module = YoloExport(fuse_batchnorm(net.eval()), input_size).eval()
    example = torch.zeros(1, 3, input_size, input_size)
    with torch.no_grad():
        torch.onnx.export(
            module,
            (example,),
            str(path),
            dynamo=False,
            opset_version=ONNX_OPSET,
            input_names=["images"],
            output_names=["output0"],
        )


@contextlib.contextmanager
def _quiet_torchscript_deprecation() -> Iterator[None]:
    """torch 2.13 deprecates TorchScript; it is still how YOLO models are exported, so it stays supported."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*torch\.jit.* is deprecated", category=DeprecationWarning)
        yield
