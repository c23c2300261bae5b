"""Training the detector on labelled images: augmentation, grid targets, the loss and the loop.

Frames are letterboxed once (the same `cv2.resize` as at inference) and kept small in memory; every epoch
sees them through a fresh random affine (scale, shift, horizontal flip: trusses hang, so never a vertical
flip), colour jitter and sensor noise. Hue jitter is kept small on purpose: hue is what tells a ripe truss
from an unripe one.

Each ground-truth box is learnt by the stride-8 cell holding its centre and the two nearest neighbour cells;
where boxes compete for a cell the smaller wins (a pick point over the truss around it). The loss is
objectness BCE over all cells, class BCE and box terms (1 - GIoU, centre L1 in cells, log-size L1) over the
positive cells, each normalised by the number of positives. The centre term is weighted up: the pick point is
a box centre, and its pixel becomes a 3-D point.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch.optim.swa_utils import AveragedModel

from harvestd.vision.boxes import PAD_VALUE
from harvestd.vision.labelled import FloatArray, IntArray, LabelledImage
from harvestd.vision.yolo import STRIDE, YoloNet, decode_boxes, with_memory_format


@dataclass(frozen=True)
class Augmentation:
    scale: tuple[float, float] = (0.8, 1.25)
    shift_px: float = 24.0
    flip: bool = True
    brightness: float = 0.25
    contrast: float = 0.2
    saturation: float = 0.25
    hue_deg: float = 3.0
    channel_gain: float = 0.06
    noise_sigma: float = 5.0
    min_visible: float = 0.4
    """A box cut by the image border is kept when at least this fraction of its area remains."""


@dataclass(frozen=True)
class TrainingSettings:
    epochs: int
    batch_size: int = 8
    learning_rate: float = 2e-3
    weight_decay: float = 5e-4
    warmup_steps: int = 100
    ema_decay: float = 0.998
    ema_warmup_steps: int = 300
    seed: int = 0
    canvas: tuple[int, int] = (256, 192)
    """Training crop (w, h), multiples of the stride: the network is fully convolutional, and crops of the
    letterboxed frame cost half of the full input per step for the same detail."""


@dataclass(frozen=True)
class GridTargets:
    """The positive cells of a batch: image index, cell row/column, box (cx, cy, w, h input px), class."""

    image: torch.Tensor
    row: torch.Tensor
    col: torch.Tensor
    boxes: torch.Tensor
    classes: torch.Tensor


def augment(
    sample: LabelledImage, canvas: tuple[int, int], rng: np.random.Generator, aug: Augmentation
) -> LabelledImage:
    """A random affine (scale, shift, mirror) into `canvas`, colour jitter and noise."""
    height, width = sample.image.shape[:2]
    s = rng.uniform(*aug.scale)
    flip = aug.flip and rng.random() < 0.5
    sx = -s if flip else s
    # Shift so that any part of an image larger than the canvas (a crop) comes into view, plus some jitter.
    span_x = abs(s * width - canvas[0]) / 2.0 + aug.shift_px
    span_y = abs(s * height - canvas[1]) / 2.0 + aug.shift_px
    tx = canvas[0] / 2.0 + rng.uniform(-span_x, span_x) - sx * (width - 1) / 2.0
    ty = canvas[1] / 2.0 + rng.uniform(-span_y, span_y) - s * (height - 1) / 2.0
    matrix = np.array([[sx, 0.0, tx], [0.0, s, ty]])
    image = cv2.warpAffine(
        sample.image,
        matrix,
        canvas,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(PAD_VALUE,) * 3,
    )
    boxes, classes = _transform_boxes(sample.boxes, sample.classes, matrix, canvas, aug.min_visible)
    return LabelledImage(_jitter_colour(image, rng, aug), boxes, classes)


def _transform_boxes(
    boxes: FloatArray, classes: IntArray, matrix: FloatArray, canvas: tuple[int, int], min_visible: float
) -> tuple[FloatArray, IntArray]:
    if len(boxes) == 0:
        return boxes.reshape(0, 4), classes
    xs = boxes[:, [0, 2]] * matrix[0, 0] + matrix[0, 2]
    ys = boxes[:, [1, 3]] * matrix[1, 1] + matrix[1, 2]
    moved = np.stack([xs.min(1), ys.min(1), xs.max(1), ys.max(1)], axis=1)
    clipped = moved.copy()
    clipped[:, 0::2] = np.clip(clipped[:, 0::2], -0.5, canvas[0] - 0.5)
    clipped[:, 1::2] = np.clip(clipped[:, 1::2], -0.5, canvas[1] - 0.5)
    area = np.prod(moved[:, 2:] - moved[:, :2], axis=1)
    kept_area = np.prod(np.clip(clipped[:, 2:] - clipped[:, :2], 0.0, None), axis=1)
    keep = kept_area >= min_visible * np.maximum(area, 1e-9)
    return clipped[keep], classes[keep]


def _jitter_colour(image: cv2.typing.MatLike, rng: np.random.Generator, aug: Augmentation) -> NDArray[np.uint8]:
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-aug.hue_deg, aug.hue_deg) / 2.0) % 180.0
    hsv[..., 1] *= rng.uniform(1 - aug.saturation, 1 + aug.saturation)
    rgb = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB).astype(np.float32)
    gain = rng.uniform(1 - aug.brightness, 1 + aug.brightness) * rng.uniform(
        1 - aug.channel_gain, 1 + aug.channel_gain, size=3
    )
    contrast = rng.uniform(1 - aug.contrast, 1 + aug.contrast)
    shaded = (rgb * gain - 128.0) * contrast + 128.0
    shaded += rng.normal(0.0, rng.uniform(0.0, aug.noise_sigma), size=shaded.shape)
    return np.clip(shaded, 0, 255).astype(np.uint8)


def assign_targets(samples: Sequence[LabelledImage], grid: tuple[int, int]) -> GridTargets:
    """Centre cell plus the two nearest neighbours for each box; the smaller box wins a contested cell."""
    rows, cols = grid
    image_ids, cell_rows, cell_cols, targets, labels = [], [], [], [], []
    for index, sample in enumerate(samples):
        owner = np.full(grid, -1, dtype=np.int64)
        owner_area = np.full(grid, np.inf)
        for k, (x0, y0, x1, y1) in enumerate(sample.boxes):
            area = (x1 - x0) * (y1 - y0)
            gx, gy = (x0 + x1) / 2.0 / STRIDE, (y0 + y1) / 2.0 / STRIDE
            col, row = int(gx), int(gy)
            side_col = col - 1 if gx - col < 0.5 else col + 1
            side_row = row - 1 if gy - row < 0.5 else row + 1
            for r, c in ((row, col), (row, side_col), (side_row, col)):
                if 0 <= r < rows and 0 <= c < cols and area < owner_area[r, c]:
                    owner[r, c], owner_area[r, c] = k, area
        owned_rows, owned_cols = np.nonzero(owner >= 0)
        owned = owner[owned_rows, owned_cols]
        b = sample.boxes[owned]
        image_ids.append(np.full(len(owned), index))
        cell_rows.append(owned_rows)
        cell_cols.append(owned_cols)
        targets.append(
            np.stack([(b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2, b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], 1)
        )
        labels.append(sample.classes[owned])
    return GridTargets(
        image=torch.from_numpy(np.concatenate(image_ids)).long(),
        row=torch.from_numpy(np.concatenate(cell_rows)).long(),
        col=torch.from_numpy(np.concatenate(cell_cols)).long(),
        boxes=torch.from_numpy(np.concatenate(targets).reshape(-1, 4)).float(),
        classes=torch.from_numpy(np.concatenate(labels)).long(),
    )


CENTRE_WEIGHT = 4.0


def yolo_loss(raw: torch.Tensor, targets: GridTargets) -> tuple[torch.Tensor, dict[str, float]]:
    """The training loss of a raw grid [B, 5 + C, H, W]; returns the total and its parts for logging."""
    cells = raw.permute(0, 2, 3, 1)
    num_classes = raw.shape[1] - 5
    positives = max(len(targets.image), 1)
    objectness = torch.zeros(cells.shape[:3])
    objectness[targets.image, targets.row, targets.col] = 1.0
    loss_obj = F.binary_cross_entropy_with_logits(cells[..., 4], objectness, reduction="sum") / positives
    if len(targets.image) == 0:
        return loss_obj, {"obj": float(loss_obj)}
    chosen = cells[targets.image, targets.row, targets.col]
    predicted = decode_boxes(chosen[:, :4], targets.col.float(), targets.row.float())
    loss_iou = (1.0 - generalized_iou(predicted, targets.boxes)).mean()
    loss_centre = ((predicted[:, :2] - targets.boxes[:, :2]).abs() / STRIDE).sum(1).mean()
    loss_size = (predicted[:, 2:].log() - targets.boxes[:, 2:].clamp(min=1.0).log()).abs().sum(1).mean()
    one_hot = F.one_hot(targets.classes, num_classes).float()
    loss_cls = F.binary_cross_entropy_with_logits(chosen[:, 5:], one_hot, reduction="sum") / positives
    total = loss_obj + loss_cls + 2.0 * loss_iou + CENTRE_WEIGHT * loss_centre + loss_size
    parts = {"obj": loss_obj, "cls": loss_cls, "iou": loss_iou, "centre": loss_centre, "size": loss_size}
    return total, {k: float(v.detach()) for k, v in parts.items()}


def generalized_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """GIoU of matching (cx, cy, w, h) boxes [P, 4]."""
    a0, a1 = a[:, :2] - a[:, 2:] / 2, a[:, :2] + a[:, 2:] / 2
    b0, b1 = b[:, :2] - b[:, 2:] / 2, b[:, :2] + b[:, 2:] / 2
    inter = (torch.minimum(a1, b1) - torch.maximum(a0, b0)).clamp(min=0).prod(1)
    union = a[:, 2:].prod(1) + b[:, 2:].prod(1) - inter
    hull = (torch.maximum(a1, b1) - torch.minimum(a0, b0)).prod(1)
    iou = inter / union.clamp(min=1e-9)
    return iou - (hull - union) / hull.clamp(min=1e-9)


def to_batch(samples: Sequence[LabelledImage]) -> torch.Tensor:
    images = np.stack([s.image for s in samples])
    return (
        torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0).contiguous(memory_format=torch.channels_last)
    )


def train_network(
    samples: Sequence[LabelledImage],
    num_classes: int,
    settings: TrainingSettings,
    augmentation: Augmentation | None = None,
    log: Callable[[str], None] | None = None,
    on_epoch_end: Callable[[int, YoloNet], None] | None = None,
) -> YoloNet:
    """Train from scratch on letterboxed `samples`; returns the EMA of the weights, in eval mode.

    `on_epoch_end(epoch, ema_net)` lets the caller keep a checkpoint (the net is in training mode and must
    not be modified)."""
    if not samples:
        raise ValueError("no training samples")
    augmentation = augmentation or Augmentation()
    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    canvas = settings.canvas
    grid = (canvas[1] // STRIDE, canvas[0] // STRIDE)
    net = with_memory_format(YoloNet(num_classes), torch.channels_last).train()
    ema = AveragedModel(net, avg_fn=_ramped_ema(settings.ema_decay, settings.ema_warmup_steps), use_buffers=True)
    optimiser = torch.optim.AdamW(net.parameters(), lr=settings.learning_rate, weight_decay=settings.weight_decay)
    steps_per_epoch = math.ceil(len(samples) / settings.batch_size)
    total_steps = settings.epochs * steps_per_epoch
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda step: _lr_factor(step, total_steps, settings.warmup_steps)
    )
    started = time.monotonic()
    for epoch in range(settings.epochs):
        order = rng.permutation(len(samples))
        sums: dict[str, float] = {}
        for start in range(0, len(order), settings.batch_size):
            batch = [augment(samples[i], canvas, rng, augmentation) for i in order[start : start + settings.batch_size]]
            loss, parts = yolo_loss(net(to_batch(batch)), assign_targets(batch, grid))
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            optimiser.step()
            schedule.step()
            ema.update_parameters(net)
            for key, value in parts.items():
                sums[key] = sums.get(key, 0.0) + value / steps_per_epoch
        if log:
            detail = " ".join(f"{k} {v:.3f}" for k, v in sums.items())
            log(f"epoch {epoch + 1}/{settings.epochs}: {detail} ({time.monotonic() - started:.0f} s)")
        if on_epoch_end:
            assert isinstance(ema.module, YoloNet)
            on_epoch_end(epoch + 1, ema.module)
    trained = ema.module
    assert isinstance(trained, YoloNet)
    return with_memory_format(trained, torch.contiguous_format).eval()


def _ramped_ema(
    decay: float, warmup_steps: int
) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor | int], torch.Tensor]:
    """EMA whose decay ramps up from 0 (as YOLOv5's): a fixed decay would keep the random initial weights
    in the average for most of a short training."""

    def average(averaged: torch.Tensor, current: torch.Tensor, updates: torch.Tensor | int) -> torch.Tensor:
        d = decay * (1.0 - math.exp(-float(updates) / warmup_steps))
        return averaged * d + current * (1.0 - d)

    return average


def _lr_factor(step: int, total: int, warmup: int) -> float:
    """Linear warm-up, then cosine decay to 5 %."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(total - warmup, 1)
    return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))
