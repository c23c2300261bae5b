"""The detector's inference runtime: an ONNX model run by onnxruntime on the CPU.

Chosen over torch and OpenCV's DNN module by `benchmarks/bench_perception.py` (figures in docs/detector.md);
it needs no torch, so the worker process never loads it for the shipped model.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from harvestd.errors import HarvestdError
from harvestd.vision.raw_model import RawModel, error_summary, require_file, to_nchw


def onnx_model(path: str | Path, threads: int) -> RawModel:
    """An ONNX file -> a `RawModel` on `threads` CPU threads; a bad file is a `HarvestdError` naming it."""
    path = Path(path)
    require_file(path)
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3  # errors only: onnxruntime warns on stderr about harmless graph details
    try:
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime's errors (InvalidProtobuf, Fail, ...) derive from Exception only
        raise HarvestdError(f"detector weights {path}: not a readable ONNX model ({error_summary(exc)})") from None
    (model_input,) = session.get_inputs()
    name = model_input.name

    def run(image: NDArray[np.uint8]) -> NDArray[np.float32]:
        try:
            outputs = session.run(None, {name: to_nchw(image)})
        except Exception as exc:  # a wrong input size: InvalidArgument, which the detector's load check reports
            raise RuntimeError(error_summary(exc)) from None
        return np.asarray(outputs[0], dtype=np.float32)

    return run
