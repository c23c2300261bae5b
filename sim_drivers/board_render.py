"""The calibration board drawn into a render: a printed ChArUco pattern on a flat board, with its depth.

Each pixel the board may cover is sampled `SUPERSAMPLE` x `SUPERSAMPLE` times: the sample's ray (the
pixel-centre rays of the colour intrinsics interpolated, the distortion being smooth) meets the board's
plane, the print is read there (bilinear, `TEXELS_PER_METRE`) and the samples are averaged over the pixel,
so that edges and corners come out antialiased at subpixel positions, as a lens and sensor blur them. The
board hides what lies behind it and is hidden by what lies in front; a white margin of `MARGIN` surrounds
the pattern, and its back is plain.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np
from numpy.typing import NDArray

from harvestd.calibration.board import ChArUcoBoard
from harvestd.drivers.camera import CameraIntrinsics
from harvestd.vision.deproject import pixel_rays, project_points
from sim_drivers.render import NEAR_CLIP, Render

FloatArray = NDArray[np.float64]

LABEL_BOARD = 3  # beside render's LABEL_GROUND and LABEL_BACKDROP
SUPERSAMPLE = 4
TEXELS_PER_METRE = 8000.0
MARGIN = 0.01  # m of white board around the printed pattern
PRINT_LEVELS = (30.0, 215.0)  # 8-bit grey of the print's black and white under the greenhouse's light
BACK_LEVEL = 90.0


@dataclasses.dataclass(frozen=True, eq=False)
class PrintedBoard:
    """A ChArUco board as printed: its pattern's size (m) and grey levels at `TEXELS_PER_METRE`."""

    size: tuple[float, float]
    texture: NDArray[np.float32]

    @classmethod
    def of(cls, board: ChArUcoBoard) -> PrintedBoard:
        low, high = PRINT_LEVELS
        texture = low + (high - low) * board.image(TEXELS_PER_METRE).astype(np.float32) / 255.0
        return cls(board.size, texture.astype(np.float32))


def draw_board(
    render: Render, intrinsics: CameraIntrinsics, camera_from_board: FloatArray, board: PrintedBoard
) -> Render:
    """`render` with the board at `camera_from_board` drawn into colour, depth and labels."""
    box = _pixel_box(intrinsics, camera_from_board, board.size)
    if box is None:
        return render
    u0, u1, v0, v1 = box
    s = SUPERSAMPLE
    offsets = (np.arange(s) + 0.5) / s - 0.5
    us = (np.arange(u0, u1)[:, None] + offsets).reshape(-1).astype(np.float32)
    vs = (np.arange(v0, v1)[:, None] + offsets).reshape(-1).astype(np.float32)
    map_u, map_v = np.meshgrid(us, vs)
    rays = cv2.remap(_ray_image(intrinsics), map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    R, t = camera_from_board[:3, :3], camera_from_board[:3, 3]
    normal = R[:, 2]
    toward = rays[..., 0] * normal[0] + rays[..., 1] * normal[1] + normal[2]  # ray . n, for rays with z = 1
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = float(normal @ t) / toward
    local = [
        (rays[..., 0] * depth - t[0]) * R[0, k] + (rays[..., 1] * depth - t[1]) * R[1, k] + (depth - t[2]) * R[2, k]
        for k in (0, 1)
    ]
    w, h = board.size
    on_board = (depth > NEAR_CLIP) & (local[0] > -MARGIN) & (local[0] < w + MARGIN)
    on_board &= (local[1] > -MARGIN) & (local[1] < h + MARGIN)
    behind = np.repeat(np.repeat(render.depth[v0:v1, u0:u1], s, axis=0), s, axis=1)
    on_board &= (behind == 0) | (depth < behind)
    if float(normal @ t) > 0:  # the camera is on the printed side
        grey = cv2.remap(
            board.texture,
            (local[0] * TEXELS_PER_METRE - 0.5).astype(np.float32),
            (local[1] * TEXELS_PER_METRE - 0.5).astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=PRINT_LEVELS[1],
        )
    else:
        grey = np.full(on_board.shape, BACK_LEVEL, dtype=np.float32)
    scene = np.repeat(np.repeat(render.color[v0:v1, u0:u1].astype(np.float32), s, axis=0), s, axis=1)
    mixed = np.where(on_board[..., None], grey[..., None], scene)
    bh, bw = v1 - v0, u1 - u0
    color, depth_out, label = render.color.copy(), render.depth.copy(), render.label.copy()
    color[v0:v1, u0:u1] = np.rint(mixed.reshape(bh, s, bw, s, 3).mean(axis=(1, 3))).astype(np.uint8)
    hits = on_board.reshape(bh, s, bw, s).sum(axis=(1, 3))
    board_depth = np.where(on_board, depth, 0.0).reshape(bh, s, bw, s).sum(axis=(1, 3)) / np.maximum(hits, 1)
    covered = hits * 2 >= s * s
    depth_out[v0:v1, u0:u1][covered] = board_depth[covered]
    label[v0:v1, u0:u1][covered] = LABEL_BOARD
    return dataclasses.replace(render, color=color, depth=depth_out, label=label)


def _pixel_box(
    intrinsics: CameraIntrinsics, camera_from_board: FloatArray, size: tuple[float, float]
) -> tuple[int, int, int, int] | None:
    """The pixels [u0, u1) x [v0, v1) the board with its margin may cover; None when it is out of view."""
    w, h = size
    corners = np.array([[-MARGIN, -MARGIN], [w + MARGIN, -MARGIN], [w + MARGIN, h + MARGIN], [-MARGIN, h + MARGIN]])
    camera = np.column_stack((corners, np.zeros(4))) @ camera_from_board[:3, :3].T + camera_from_board[:3, 3]
    if np.any(camera[:, 2] <= NEAR_CLIP):
        return None
    uv = project_points(intrinsics, camera)
    u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 2
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 3
    u0, u1 = max(u0, 0), min(u1, intrinsics.width)
    v0, v1 = max(v0, 0), min(v1, intrinsics.height)
    return None if u0 >= u1 or v0 >= v1 else (int(u0), int(u1), int(v0), int(v1))


@functools.lru_cache(maxsize=4)
def _ray_image(intrinsics: CameraIntrinsics) -> NDArray[np.float32]:
    """(H, W, 2) float32 normalised coordinates of the pixel centres, for `cv2.remap`."""
    return np.ascontiguousarray(pixel_rays(intrinsics), dtype=np.float32)
