"""Box geometry of the detector: letterboxing an image into the square network input, and NMS.

Coordinates follow OpenCV's pixel convention: pixel (i, j) has its centre at (i, j). `cv2.resize` maps a
destination pixel centre x_d to the source point (x_d + 0.5) / r - 0.5, so the letterbox transform is that
affine map plus the padding, and its inverse is exact to floating point. This matters here: the pick point is
the centre of a small box and half a pixel at 640x480 is already half a millimetre at the working range.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

PAD_VALUE = 114  # the grey YOLOv5/v8 pad with; exported models expect it


@dataclass(frozen=True)
class Letterbox:
    """How an image of `source_size` (w, h) sits in the square network input of side `size`."""

    source_size: tuple[int, int]
    size: int
    scale_x: float
    scale_y: float
    pad_x: int
    pad_y: int

    @classmethod
    def fit(cls, width: int, height: int, size: int) -> Letterbox:
        """Scale to fit the longer side, keep the aspect ratio, pad the rest evenly."""
        ratio = min(size / width, size / height)
        new_w = max(1, min(size, round(width * ratio)))
        new_h = max(1, min(size, round(height * ratio)))
        return cls(
            source_size=(width, height),
            size=size,
            scale_x=new_w / width,
            scale_y=new_h / height,
            pad_x=(size - new_w) // 2,
            pad_y=(size - new_h) // 2,
        )

    @property
    def resized_size(self) -> tuple[int, int]:
        return round(self.source_size[0] * self.scale_x), round(self.source_size[1] * self.scale_y)

    def apply(self, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The letterboxed image, `size` x `size` x channels."""
        new_w, new_h = self.resized_size
        resized: cv2.typing.MatLike = image
        if (new_w, new_h) != (image.shape[1], image.shape[0]):
            shrinking = new_w < image.shape[1]
            resized = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
        out = np.full((self.size, self.size, image.shape[2]), PAD_VALUE, dtype=np.uint8)
        out[self.pad_y : self.pad_y + new_h, self.pad_x : self.pad_x + new_w] = resized
        return out

    def to_input(self, points: FloatArray) -> FloatArray:
        """Source-image points (..., 2k) [x, y, x, y, ...] -> network-input points."""
        p = np.asarray(points, dtype=float).copy()
        p[..., 0::2] = (p[..., 0::2] + 0.5) * self.scale_x - 0.5 + self.pad_x
        p[..., 1::2] = (p[..., 1::2] + 0.5) * self.scale_y - 0.5 + self.pad_y
        return p

    def to_source(self, points: FloatArray) -> FloatArray:
        """Network-input points (..., 2k) -> source-image points; the inverse of `to_input`."""
        p = np.asarray(points, dtype=float).copy()
        p[..., 0::2] = (p[..., 0::2] - self.pad_x + 0.5) / self.scale_x - 0.5
        p[..., 1::2] = (p[..., 1::2] - self.pad_y + 0.5) / self.scale_y - 0.5
        return p


def cxcywh_to_xyxy(boxes: FloatArray) -> FloatArray:
    b = np.asarray(boxes, dtype=float)
    half = b[..., 2:4] / 2.0
    return np.concatenate([b[..., 0:2] - half, b[..., 0:2] + half], axis=-1)


def box_iou(a: FloatArray, b: FloatArray) -> FloatArray:
    """Pairwise IoU of xyxy boxes: (n, 4) x (m, 4) -> (n, m)."""
    a = np.asarray(a, dtype=float)[:, None, :]
    b = np.asarray(b, dtype=float)[None, :, :]
    w = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0.0, None)
    h = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0.0, None)
    inter = w * h
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return inter / np.maximum(area_a + area_b - inter, 1e-12)


def nms(boxes: FloatArray, scores: FloatArray, iou_threshold: float) -> NDArray[np.intp]:
    """Greedy non-maximum suppression: indices of the kept boxes, best score first."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    order = np.argsort(-np.asarray(scores, dtype=float), kind="stable")
    keep: list[int] = []
    while order.size:
        best = int(order[0])
        keep.append(best)
        if order.size == 1:
            break
        overlap = box_iou(boxes[best : best + 1], boxes[order[1:]])[0]
        order = order[1:][overlap <= iou_threshold]
    return np.asarray(keep, dtype=np.intp)


def batched_nms(
    boxes: FloatArray, scores: FloatArray, classes: NDArray[np.intp], iou_threshold: float
) -> NDArray[np.intp]:
    """NMS within each class only (a pick point never suppresses the truss around it)."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    if boxes.shape[0] == 0:
        return np.zeros(0, dtype=np.intp)
    offset = (boxes.max() + 1.0) * np.asarray(classes, dtype=float)[:, None]
    return nms(boxes + offset, scores, iou_threshold)
