"""What every detector runtime shares: the raw-model signature, its input tensor and error wording."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from harvestd.errors import HarvestdError

RawModel = Callable[[NDArray[np.uint8]], NDArray[np.float32]]
"""A letterboxed RGB image S x S x 3 uint8 -> the model's raw output tensor."""


def to_nchw(image: NDArray[np.uint8]) -> NDArray[np.float32]:
    """S x S x 3 uint8 -> the exported models' input [1, 3, S, S] float32 in [0, 1]."""
    return np.multiply(image.transpose(2, 0, 1)[None], np.float32(1.0 / 255.0), dtype=np.float32)


def require_file(path: Path) -> None:
    if not path.is_file():
        raise HarvestdError(f"detector weights {path}: no such file")


def error_summary(exc: BaseException) -> str:
    text = str(exc).strip()
    for line in text.splitlines():
        if line.strip():
            return line.strip()[:200]
    return type(exc).__name__
