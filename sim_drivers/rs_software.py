"""Simulated D415 frames as a librealsense recording, so the RealSense driver's own pipeline can run
without a camera.

A `pyrealsense2.software_device` is wired like a D415: a "Stereo Module" with a z16 depth stream (depth
units 0.001 m) and an "RGB Camera" with an rgb8 colour stream, each with its own intrinsics, and the
depth-to-colour extrinsics registered, with the depth-and-colour frame matcher. `rs.recorder` writes what
flows through it to a ROS 2 sqlite bag (`.db3`; this build refuses `.bag`), which
`rs.config.enable_device_from_file` plays back through a real `rs.pipeline`, intrinsics, extrinsics and
`rs.align` intact.

The depth stream is rendered from the depth imager's own viewpoint (15 mm beside the colour camera, with
its own undistorted intrinsics), so the recording is not pre-aligned: `rs.align` in the driver does the
work a real D415 needs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyrealsense2 as rs
from numpy.typing import NDArray

from harvestd.config import CameraConfig
from harvestd.drivers.camera import CameraIntrinsics
from sim_drivers.d415 import DEPTH_SCALE, DepthErrorModel, NoiseBank, d415_intrinsics
from sim_drivers.greenhouse import Greenhouse
from sim_drivers.render import CameraView, Render, Scene

DEVICE_NAME = "Intel RealSense D415 (simulated)"
SERIAL = "000000000415"
DEPTH_FROM_COLOUR = (-0.015, 0.0, 0.0)  # the depth imager's origin in the colour optical frame, metres

_RS_MODELS = {
    "none": rs.distortion.none,
    "brown_conrady": rs.distortion.brown_conrady,
    "inverse_brown_conrady": rs.distortion.inverse_brown_conrady,
    "modified_brown_conrady": rs.distortion.modified_brown_conrady,
}


def depth_intrinsics(width: int = 640, height: int = 480) -> CameraIntrinsics:
    """D415-like depth intrinsics: rectified (no distortion), a slightly wider view than the colour camera."""
    scale = width / 640.0
    return CameraIntrinsics(
        width, height, 598.4 * scale, 598.4 * scale, (width - 1) / 2.0 - 1.1, (height - 1) / 2.0 + 0.7
    )


def to_rs_intrinsics(intrinsics: CameraIntrinsics) -> rs.intrinsics:
    out = rs.intrinsics()
    out.width, out.height = intrinsics.width, intrinsics.height
    out.fx, out.fy, out.ppx, out.ppy = intrinsics.fx, intrinsics.fy, intrinsics.ppx, intrinsics.ppy
    out.model = _RS_MODELS[intrinsics.model]
    out.coeffs = list(intrinsics.coeffs)
    return out


class SoftwareD415:
    """A software device shaped like a D415 whose frames are written to a `.db3` recording."""

    def __init__(
        self, path: str | Path, color: CameraIntrinsics, depth: CameraIntrinsics, fps: int, depth_scale: float
    ) -> None:
        if Path(path).suffix != ".db3":
            raise ValueError(f"{path}: librealsense records ROS 2 bags here; the file must end in .db3")
        self._fps, self._depth_scale = fps, depth_scale
        self._device = rs.software_device()
        self._device.register_info(rs.camera_info.name, DEVICE_NAME)
        self._device.register_info(rs.camera_info.serial_number, SERIAL)
        self._depth_sensor = self._device.add_sensor("Stereo Module")
        self._depth_sensor.add_read_only_option(rs.option.depth_units, depth_scale)
        self._color_sensor = self._device.add_sensor("RGB Camera")
        self._depth_profile = self._depth_sensor.add_video_stream(
            _stream(rs.stream.depth, 0, depth, fps, rs.format.z16, 2)
        )
        self._color_profile = self._color_sensor.add_video_stream(
            _stream(rs.stream.color, 1, color, fps, rs.format.rgb8, 3)
        )
        extrinsics = rs.extrinsics()
        extrinsics.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        extrinsics.translation = list(DEPTH_FROM_COLOUR)  # p_colour = p_depth + t: the depth origin in colour
        self._depth_profile.register_extrinsics_to(self._color_profile, extrinsics)
        self._device.create_matcher(rs.matchers.dlr_c)
        self._recorder = rs.recorder(str(path), self._device)
        self._sync = rs.syncer()
        self._sensors = self._recorder.query_sensors()
        for sensor in self._sensors:
            sensor.open(sensor.get_stream_profiles()[0])
            sensor.start(self._sync)

    def push(self, color: NDArray[np.uint8], depth: NDArray[np.uint16], frame_number: int, timestamp_ms: float) -> None:
        """One colour and one depth frame with the same device timestamp and counter."""
        for sensor, profile, pixels, bpp in (
            (self._depth_sensor, self._depth_profile, np.ascontiguousarray(depth, dtype=np.uint16), 2),
            (self._color_sensor, self._color_profile, np.ascontiguousarray(color, dtype=np.uint8), 3),
        ):
            frame = rs.software_video_frame()
            frame.pixels = pixels
            frame.bpp = bpp
            frame.stride = pixels.shape[1] * bpp
            frame.timestamp = float(timestamp_ms)
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = int(frame_number)
            frame.profile = profile.as_video_stream_profile()
            if bpp == 2:
                frame.depth_units = self._depth_scale
            sensor.on_video_frame(frame)
        while self._sync.poll_for_frames():  # drain the matcher so it never holds frames back
            pass

    def close(self) -> None:
        """Stop the sensors and finish the file."""
        for sensor in self._sensors:
            sensor.stop()
            sensor.close()
        self._sensors = []
        del self._recorder


def _stream(
    kind: rs.stream, uid: int, intrinsics: CameraIntrinsics, fps: int, fmt: rs.format, bpp: int
) -> rs.video_stream:
    stream = rs.video_stream()
    stream.type, stream.index, stream.uid = kind, 0, uid
    stream.width, stream.height, stream.fps = intrinsics.width, intrinsics.height, fps
    stream.bpp, stream.fmt = bpp, fmt
    stream.intrinsics = to_rs_intrinsics(intrinsics)
    return stream


@dataclass(frozen=True)
class Clip:
    """What a recording holds, for tests to compare the playback against."""

    path: Path
    frames: int
    timestamps_ms: tuple[float, ...]
    color_intrinsics: CameraIntrinsics
    depth_intrinsics: CameraIntrinsics
    depth_scale: float


def record_clip(
    path: str | Path,
    greenhouse: Greenhouse,
    camera: CameraConfig,
    frames: int = 8,
    seed: int = 0,
    gap_after: int | None = None,
    gap_s: float = 0.0,
    errors: DepthErrorModel | None = None,
    draw: Callable[[Render, CameraView], Render] | None = None,
) -> Clip:
    """Record `frames` simulated D415 frames of the greenhouse at the configured size and rate.

    Playback in real time repeats the recording's own pace, so frames are pushed at the frame rate
    (the clip takes about frames / fps seconds to record). With `gap_after`, the stream pauses for
    `gap_s` after that many frames (device timestamps jump too), as a camera whose stream stops.
    `draw` adds to each imager's render what the greenhouse does not hold (the calibration board),
    given that imager's view.
    """
    color_intr = d415_intrinsics(camera.width, camera.height)
    depth_intr = depth_intrinsics(camera.width, camera.height)
    color_view = CameraView.from_config(camera, color_intr)
    depth_pose = color_view.base_from_camera.copy()
    depth_pose[:3, 3] += depth_pose[:3, :3] @ np.asarray(DEPTH_FROM_COLOUR)
    depth_view = CameraView(depth_intr, depth_pose)
    color_render = Scene(greenhouse, color_view).render()
    depth_render = Scene(greenhouse, depth_view).render()
    if draw is not None:
        color_render, depth_render = draw(color_render, color_view), draw(depth_render, depth_view)
    rng = np.random.default_rng(seed)
    errors = errors or DepthErrorModel()
    noise = NoiseBank(depth_render.depth.shape, rng)
    clip = []
    for k in range(frames):
        pause = gap_s if gap_after is not None and k == gap_after else 0.0
        timestamp = k * 1000.0 / camera.fps + (gap_s * 1000.0 if gap_after is not None and k >= gap_after else 0.0)
        depth = errors.apply(depth_render.depth, depth_intr.fx, rng, noise.draw(rng))
        grain = rng.integers(-3, 4, color_render.color.shape, dtype=np.int8)
        color = np.clip(color_render.color.astype(np.int16) + grain, 0, 255).astype(np.uint8)
        clip.append((pause, color, depth, timestamp))
    device = SoftwareD415(path, color_intr, depth_intr, camera.fps, DEPTH_SCALE)
    try:
        start = time.monotonic()
        for k, (pause, color, depth, timestamp) in enumerate(clip):
            start += pause
            time.sleep(max(0.0, start + k / camera.fps - time.monotonic()))
            device.push(color, depth, k, timestamp)
    finally:
        device.close()
    return Clip(Path(path), frames, tuple(c[3] for c in clip), color_intr, depth_intr, DEPTH_SCALE)
