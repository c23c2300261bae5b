"""A small one-stage, anchor-free YOLO-style network and the decoding of its grid.

The backbone halves the resolution five times (conv-BN-SiLU stages with a residual block each), a light FPN
brings the stride-16 and stride-32 context back up to stride 8, and one 1x1 head predicts per stride-8 cell
`[tx, ty, tw, th, objectness, class logits...]`. One stride-8 grid serves both the large truss boxes (the
FPN gives each cell the context) and the small pick-point boxes, whose centre is what must be precise; a
cell regresses its centre anywhere in [-0.5, 1.5] cells (as YOLOv5), so a box is learnt by its own cell and
its two nearest neighbours.

`decode_grid` turns the raw map into the common exported-YOLO layout `[B, N, 4 + 1 + C]` (centre x, centre
y, width, height in input pixels; objectness; class probabilities), which is also what `YoloExport`
(TorchScript and ONNX export) emits, so every weight format goes through the same post-processing.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

STRIDE = 8
MAX_LOG_SIZE = 6.0  # exp(6) * 8 px: no box is larger than the input; keeps exp finite for a raw net


@dataclass(frozen=True)
class YoloArch:
    """The widths of the five backbone stages and of the FPN; stored with the weights."""

    widths: tuple[int, int, int, int, int] = (16, 24, 48, 64, 96)
    neck: int = 48

    def to_json(self) -> dict[str, object]:
        return {"widths": list(self.widths), "neck": self.neck}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> YoloArch:
        widths = tuple(int(w) for w in data["widths"])
        if len(widths) != 5 or not all(w > 0 for w in widths):
            raise ValueError(f"expected 5 positive stage widths, got {widths}")
        w1, w2, w3, w4, w5 = widths
        return cls(widths=(w1, w2, w3, w4, w5), neck=int(data["neck"]))


def conv_bn_silu(c_in: int, c_out: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, bias=False), nn.BatchNorm2d(c_out), nn.SiLU(inplace=True)
    )


class Residual(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(conv_bn_silu(channels, channels, 1), conv_bn_silu(channels, channels, 3))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class YoloNet(nn.Module):
    """Image batch [B, 3, S, S] (RGB in [0, 1]) -> raw grid [B, 5 + C, S/8, S/8]."""

    def __init__(self, num_classes: int, arch: YoloArch | None = None) -> None:
        super().__init__()
        self.arch = arch or YoloArch()
        self.num_classes = num_classes
        w1, w2, w3, w4, w5 = self.arch.widths
        n = self.arch.neck
        self.stem = conv_bn_silu(3, w1, 3, 2)
        self.stage2 = nn.Sequential(conv_bn_silu(w1, w2, 3, 2), Residual(w2))
        self.stage3 = nn.Sequential(conv_bn_silu(w2, w3, 3, 2), Residual(w3))
        self.stage4 = nn.Sequential(conv_bn_silu(w3, w4, 3, 2), Residual(w4))
        self.stage5 = nn.Sequential(conv_bn_silu(w4, w5, 3, 2), Residual(w5))
        self.lateral5 = conv_bn_silu(w5, n, 1)
        self.fuse4 = conv_bn_silu(n + w4, n, 3)
        self.fuse3 = nn.Sequential(conv_bn_silu(n + w3, n, 3), conv_bn_silu(n, n, 3))
        self.up = nn.Upsample(scale_factor=2.0, mode="nearest")
        self.head = nn.Conv2d(n, 5 + num_classes, 1)
        self._init_head_bias()

    def _init_head_bias(self) -> None:
        """Objectness and classes start near 1 % (RetinaNet's prior), so early training is not swamped."""
        with torch.no_grad():
            assert self.head.bias is not None
            self.head.bias.zero_()
            self.head.bias[4:].fill_(-4.6)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c3 = self.stage3(self.stage2(self.stem(x)))
        c4 = self.stage4(c3)
        c5 = self.stage5(c4)
        p4 = self.fuse4(torch.cat([self.up(self.lateral5(c5)), c4], 1))
        p3 = self.fuse3(torch.cat([self.up(p4), c3], 1))
        return self.head(p3)


def grid_centres(height: int, width: int, device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell indices (gx, gy), each [H, W] float."""
    gy, gx = torch.meshgrid(
        torch.arange(height, dtype=torch.float32, device=device),
        torch.arange(width, dtype=torch.float32, device=device),
        indexing="ij",
    )
    return gx, gy


def decode_boxes(raw: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
    """Raw [..., 4] (tx, ty, tw, th) at cells (gx, gy) -> (cx, cy, w, h) in input pixels."""
    cx = (gx + raw[..., 0].sigmoid() * 2.0 - 0.5) * STRIDE
    cy = (gy + raw[..., 1].sigmoid() * 2.0 - 0.5) * STRIDE
    w = raw[..., 2].clamp(max=MAX_LOG_SIZE).exp() * STRIDE
    h = raw[..., 3].clamp(max=MAX_LOG_SIZE).exp() * STRIDE
    return torch.stack([cx, cy, w, h], dim=-1)


def decode_grid(raw: torch.Tensor) -> torch.Tensor:
    """Raw grid [B, 5 + C, H, W] -> [B, H * W, 5 + C]: cx, cy, w, h (input pixels), objectness, class probs."""
    b, channels, h, w = raw.shape
    cells = raw.permute(0, 2, 3, 1)
    gx, gy = grid_centres(h, w, raw.device)
    boxes = decode_boxes(cells[..., :4], gx, gy)
    scores = cells[..., 4:].sigmoid()
    return torch.cat([boxes, scores], dim=-1).reshape(b, h * w, channels)


class YoloExport(nn.Module):
    """The network with its decoding, as exported to TorchScript or ONNX: [1, 3, S, S] -> [1, N, 5 + C].

    The grid is a buffer computed for the fixed input size, so the exported graph holds no shape-dependent
    arange/meshgrid that OpenCV's DNN importer might not follow.
    """

    gx: torch.Tensor  # buffers: cell columns and rows, [1, cells * cells]
    gy: torch.Tensor

    def __init__(self, net: YoloNet, input_size: int) -> None:
        super().__init__()
        self.net = net
        cells = input_size // STRIDE
        gx, gy = grid_centres(cells, cells)
        self.register_buffer("gx", gx.reshape(1, cells * cells))
        self.register_buffer("gy", gy.reshape(1, cells * cells))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        raw = self.net(images)
        b, channels = raw.shape[0], raw.shape[1]
        cells = raw.reshape(b, channels, -1).permute(0, 2, 1)
        boxes = decode_boxes(cells[..., :4], self.gx, self.gy)
        return torch.cat([boxes, cells[..., 4:].sigmoid()], dim=-1)


def fuse_batchnorm(net: YoloNet) -> YoloNet:
    """A copy with every BatchNorm folded into its convolution: the same function, faster on a CPU."""
    fused = copy.deepcopy(net).eval()
    for module in fused.modules():
        if not (isinstance(module, nn.Sequential) and len(module) == 3):
            continue
        conv, norm = module[0], module[1]
        if isinstance(conv, nn.Conv2d) and isinstance(norm, nn.BatchNorm2d):
            module[0] = fuse_conv_bn_eval(conv, norm)
            module[1] = nn.Identity()
    return fused


ModuleT = TypeVar("ModuleT", bound=nn.Module)


def with_memory_format(module: ModuleT, memory_format: torch.memory_format) -> ModuleT:
    """`module.to(memory_format=...)`, which torch accepts but its type hints leave out."""
    return module.to(memory_format=memory_format)  # type: ignore[call-overload]
