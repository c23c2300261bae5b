"""The truss and pick-point detector: colour image -> `Detection`s in image pixels.

Weights come from `detector.weights` (empty: the model shipped in `harvestd/vision/weights/`, an ONNX export of
the harvestd weights beside it) in the format `detector.format`: "onnx" (run by onnxruntime), "harvestd" (this
package's own `.pt`, run by torch), "torchscript" (`torch.jit.load`) or "auto" (by file name: `.onnx` is ONNX;
`.torchscript`, `.ts`, `.jit` are TorchScript; `.pt` and `.pth` are TorchScript when the archive holds code,
else harvestd). torch is imported only for the torch formats.

An exported model (TorchScript or ONNX) takes one letterboxed RGB image `[1, 3, S, S]`, float32 in [0, 1],
padded with grey 114 (as YOLOv5/v8 train), `S = detector.input_size`, and returns one tensor in either
common layout, with `C = len(detector.class_names)` classes in that order:

- `[1, N, 5 + C]` (YOLOv5): centre x, centre y, width, height in input pixels, objectness, C class
  probabilities; a box's score is objectness times its best class probability;
- `[1, 4 + C, N]` (YOLOv8): the same without objectness, one box per column; the score is the best class
  probability.

The leading batch axis may be missing. Scores must already be probabilities (the exporters of both apply the
sigmoid). Post-processing is shared by every format: score threshold, NMS within each class, undoing the
letterbox.
"""

from __future__ import annotations

import importlib.resources
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from harvestd.config import DetectorConfig
from harvestd.errors import HarvestdError
from harvestd.vision.boxes import Letterbox, batched_nms, cxcywh_to_xyxy
from harvestd.vision.onnx_runtime import onnx_model
from harvestd.vision.raw_model import RawModel, error_summary

SHIPPED_WEIGHTS = "truss_yolo.pt"
SHIPPED_MODEL = "truss_yolo.onnx"
TORCHSCRIPT_SUFFIXES = (".torchscript", ".ts", ".jit")
MAX_CANDIDATES = 300  # best-scoring boxes that go into NMS: bounds its cost on a noisy frame


@dataclass(frozen=True)
class Detection:
    class_name: str
    score: float
    box: tuple[float, float, float, float]
    """x0, y0, x1, y1 in image pixels (pixel centres at integers, as OpenCV)."""

    @property
    def centre(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.box
        return (x0 + x1) / 2.0, (y0 + y1) / 2.0

    def contains(self, point: tuple[float, float], margin: float = 0.0) -> bool:
        """Whether `point` lies in the box grown by `margin` times its size on every side."""
        x0, y0, x1, y1 = self.box
        mx, my = margin * (x1 - x0), margin * (y1 - y0)
        return x0 - mx <= point[0] <= x1 + mx and y0 - my <= point[1] <= y1 + my


def shipped_weights_path() -> Path:
    """The shipped harvestd weights: what training writes and the ONNX model is exported from."""
    return Path(str(importlib.resources.files("harvestd.vision") / "weights" / SHIPPED_WEIGHTS))


def shipped_model_path() -> Path:
    """The shipped ONNX export of `shipped_weights_path()`: what the detector runs by default."""
    return shipped_weights_path().with_name(SHIPPED_MODEL)


class Detector:
    """Letterbox, run a model, decode, NMS, map back to the image. Construct with `from_config`."""

    def __init__(self, model: RawModel, config: DetectorConfig, source: str) -> None:
        self._model = model
        self.config = config
        self.source = source
        self._letterboxes: dict[tuple[int, int], Letterbox] = {}
        self._check_output()

    @classmethod
    def from_config(cls, config: DetectorConfig) -> Detector:
        path = Path(config.weights) if config.weights else shipped_model_path()
        kind = _resolve_format(path, config.format)
        cv2.setNumThreads(config.threads)  # the letterbox's resize, within the same thread budget
        if kind == "onnx":
            return cls(onnx_model(path, config.threads), config, str(path))
        from harvestd.vision import torch_runtime  # torch loads only for a model that needs it

        if kind == "torchscript":
            return cls(torch_runtime.torchscript_model(path, config.threads), config, str(path))
        return cls(torch_runtime.harvestd_model(path, config), config, str(path))

    def detect(self, color: NDArray[np.uint8]) -> tuple[Detection, ...]:
        """All detections above `score_threshold` in an RGB image, best first within each class."""
        if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
            raise ValueError(f"expected an H x W x 3 uint8 RGB image, got {color.shape} {color.dtype}")
        height, width = color.shape[:2]
        letterbox = self._letterboxes.get((width, height))
        if letterbox is None:
            letterbox = self._letterboxes[(width, height)] = Letterbox.fit(width, height, self.config.input_size)
        boxes, scores, classes = parse_output(self._model(letterbox.apply(color)), len(self.config.class_names))
        keep = np.flatnonzero(scores >= self.config.score_threshold)
        keep = keep[np.argsort(-scores[keep], kind="stable")[:MAX_CANDIDATES]]
        boxes, scores, classes = cxcywh_to_xyxy(boxes[keep]), scores[keep], classes[keep]
        kept = batched_nms(boxes, scores, classes, self.config.nms_iou)
        image_boxes = letterbox.to_source(boxes[kept])
        image_boxes[:, 0::2] = np.clip(image_boxes[:, 0::2], -0.5, width - 0.5)
        image_boxes[:, 1::2] = np.clip(image_boxes[:, 1::2], -0.5, height - 0.5)
        detections = tuple(
            Detection(self.config.class_names[int(c)], float(s), (float(x0), float(y0), float(x1), float(y1)))
            for (x0, y0, x1, y1), s, c in zip(image_boxes, scores[kept], classes[kept], strict=True)
        )
        return self._without_nested_pick_points(detections)

    def _without_nested_pick_points(self, detections: tuple[Detection, ...]) -> tuple[Detection, ...]:
        """Drop a pick point whose centre lies in a better pick point's box: two small boxes a few pixels apart
        overlap too little for IoU-based NMS, yet they are one cutting point."""
        kept: list[Detection] = []
        for detection in detections:  # best first within each class
            if detection.class_name == self.config.pick_point_class and any(
                k.class_name == detection.class_name and k.contains(detection.centre) for k in kept
            ):
                continue
            kept.append(detection)
        return tuple(kept)

    def ripe_pick_points(self, detections: tuple[Detection, ...]) -> tuple[Detection, ...]:
        """The pick points that belong to a ripe truss (harvest targets), best first.

        A pick point belongs to the truss box that contains it (grown by 10 %) whose top edge is nearest: the
        peduncle is cut just above its own truss, which may overlap a neighbour's box. It counts only when
        that truss is of `ripe_class`.
        """
        pick_class, ripe_class = self.config.pick_point_class, self.config.ripe_class
        trusses = [d for d in detections if d.class_name != pick_class]
        targets = []
        for point in (d for d in detections if d.class_name == pick_class):
            holders = [t for t in trusses if t.contains(point.centre, margin=0.1)]
            if holders:
                owner = min(holders, key=lambda t: abs(t.box[1] - point.centre[1]))
                if owner.class_name == ripe_class:
                    targets.append(point)
        return tuple(sorted(targets, key=lambda d: -d.score))

    def _check_output(self) -> None:
        """Run one blank image at load time, so a model of the wrong shape fails here, naming the file."""
        size = self.config.input_size
        try:
            raw = self._model(np.zeros((size, size, 3), dtype=np.uint8))
            parse_output(raw, len(self.config.class_names))
        except (RuntimeError, ValueError) as exc:
            raise HarvestdError(f"detector weights {self.source}: {error_summary(exc)}") from None


def parse_output(raw: NDArray[np.float32], num_classes: int) -> tuple[NDArray, NDArray, NDArray[np.intp]]:
    """An exported-YOLO output -> (cx cy w h boxes [N, 4], best scores [N], class indices [N])."""
    out = np.asarray(raw, dtype=np.float32)
    if out.ndim == 3 and out.shape[0] == 1:
        out = out[0]
    with_objectness, without = 5 + num_classes, 4 + num_classes
    if out.ndim != 2:
        raise ValueError(
            f"model output has shape {list(np.shape(raw))}; expected [1, N, {with_objectness}] or [1, {without}, N]"
        )
    if out.shape[0] < out.shape[1]:
        out = out.T  # [4 + C, N]: a model has far more candidate boxes than values per box
    if out.shape[1] == with_objectness:
        class_scores = out[:, 4:5] * out[:, 5:]
    elif out.shape[1] == without:
        class_scores = out[:, 4:]
    else:
        raise ValueError(
            f"model output has shape {list(np.shape(raw))}; expected [1, N, {with_objectness}] or [1, {without}, N] "
            f"for the {num_classes} classes of detector.class_names"
        )
    classes = np.argmax(class_scores, axis=1)
    return out[:, :4].astype(float), class_scores[np.arange(len(out)), classes].astype(float), classes


def _resolve_format(path: Path, fmt: str) -> str:
    if fmt != "auto":
        return fmt
    suffix = path.suffix.lower()
    if suffix == ".onnx":
        return "onnx"
    if suffix in TORCHSCRIPT_SUFFIXES:
        return "torchscript"
    if suffix in (".pt", ".pth"):
        return "torchscript" if _is_torchscript_archive(path) else "harvestd"
    raise HarvestdError(
        f"detector weights {path}: cannot tell the format from the file name; set detector.format "
        f'("harvestd", "torchscript" or "onnx")'
    )


def _is_torchscript_archive(path: Path) -> bool:
    """TorchScript archives carry a `code/` folder; `torch.save` zips do not."""
    try:
        with zipfile.ZipFile(path) as archive:
            return any("/code/" in name for name in archive.namelist())
    except (OSError, zipfile.BadZipFile):
        return False
