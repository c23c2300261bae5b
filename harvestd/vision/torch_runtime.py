"""Running the detector with torch: harvestd weights (fused, channels-last) and TorchScript files.

Kept for training and for weights not exported to ONNX; `Detector.from_config` imports it only for those.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from harvestd.config import DetectorConfig
from harvestd.errors import HarvestdError
from harvestd.vision.model_io import load_torchscript, load_weights
from harvestd.vision.raw_model import RawModel
from harvestd.vision.yolo import YoloExport, fuse_batchnorm, with_memory_format


def harvestd_model(path: Path, config: DetectorConfig) -> RawModel:
    """A harvestd `.pt` -> its fused network with decoding, checked against the configured classes."""
    weights = load_weights(path)
    if len(weights.class_names) != len(config.class_names):
        raise HarvestdError(
            f"detector weights {path}: the model has {len(weights.class_names)} classes "
            f"{list(weights.class_names)}, detector.class_names names {len(config.class_names)}"
        )
    if config.input_size % 32:
        raise HarvestdError(f"detector.input_size: {config.input_size} is not a multiple of 32 (the network's stride)")
    torch.set_num_threads(config.threads)
    module = YoloExport(fuse_batchnorm(weights.net), config.input_size).eval()
    return torch_model(with_memory_format(module, torch.channels_last))


def torchscript_model(path: Path, threads: int) -> RawModel:
    torch.set_num_threads(threads)
    return torch_model(load_torchscript(path))


def torch_model(module: torch.nn.Module) -> RawModel:
    def run(image: NDArray[np.uint8]) -> NDArray[np.float32]:
        # HWC -> NCHW as a view: the strides are channels-last, which the fused network is laid out for.
        batch = torch.from_numpy(image).permute(2, 0, 1).unsqueeze(0).float().div_(255.0)
        with torch.inference_mode():
            out = module(batch)
        if isinstance(out, tuple | list):
            out = out[0]
        if not isinstance(out, torch.Tensor):
            raise ValueError(f"model returned {type(out).__name__}, expected a tensor")
        return out.numpy()

    return run
