"""The RealSense D415 through pyrealsense2: depth aligned to colour, from a background capture thread.

`connect()` starts an `rs.pipeline` with the configured depth (z16) and colour (rgb8) streams, reads the
depth scale and the colour intrinsics from the device, and starts a thread that waits for framesets,
aligns depth to colour (`rs.align`) and keeps only the newest frame. `read(timeout)` blocks for a frame
newer than the last one it returned; `read_latest(max_age)` never waits and refuses a frame older than
`max_age`. After `camera.reset_after_failures` consecutive frame timeouts the thread restarts the
pipeline, resetting the USB device first (`hardware_reset`) when it is a live camera; if the camera
does not come back it keeps retrying with a growing pause, and reads say why they get nothing.

Given a recorded file (`.db3`; see `sim_drivers/rs_software.py`), the same code runs on
`rs.config.enable_device_from_file`: the tests drive the real pipeline, align and threading that way.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np
import pyrealsense2 as rs

from harvestd.config import CameraConfig
from harvestd.drivers.camera import (
    Camera,
    CameraError,
    CameraIntrinsics,
    CameraNotConnectedError,
    CameraTimeoutError,
    DistortionModel,
    RgbdFrame,
    StaleFrameError,
)

log = logging.getLogger(__name__)

_POLL_S = 0.05  # the capture thread's wait per try, so that stop requests are seen promptly
_REENUMERATE_S = 10.0  # how long a reset camera has to reappear on the bus
_RETRY_S = (0.5, 5.0)  # first and longest pause between restart attempts
_MODELS: dict[str, DistortionModel] = {
    "none": "none",
    "brown_conrady": "brown_conrady",
    "inverse_brown_conrady": "inverse_brown_conrady",
    "modified_brown_conrady": "modified_brown_conrady",
}


def intrinsics_from_rs(intrinsics: rs.intrinsics) -> CameraIntrinsics:
    """The contract's intrinsics from pyrealsense2's (only the models a D415 reports are accepted)."""
    name = intrinsics.model.name
    if name not in _MODELS:
        raise CameraError(f"RealSense: unsupported distortion model {name!r} of the colour stream")
    k1, k2, p1, p2, k3 = (float(c) for c in intrinsics.coeffs)
    return CameraIntrinsics(
        width=int(intrinsics.width),
        height=int(intrinsics.height),
        fx=float(intrinsics.fx),
        fy=float(intrinsics.fy),
        ppx=float(intrinsics.ppx),
        ppy=float(intrinsics.ppy),
        model=_MODELS[name],
        coeffs=(k1, k2, p1, p2, k3),
    )


class RealSenseCamera(Camera):
    """A D415 (or a recording of one) behind the camera contract."""

    def __init__(self, config: CameraConfig, playback: str | Path | None = None, real_time: bool = True) -> None:
        self.config = config
        self.playback = Path(playback) if playback is not None else None
        self.real_time = real_time
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._pipeline: rs.pipeline | None = None
        self._align = rs.align(rs.stream.color)
        self._device_serial = config.serial
        self._latest: RgbdFrame | None = None
        self._sequence = 0  # frames received since connect
        self._read_sequence = 0  # the last frame `read` returned
        self._fault: str | None = None
        self.depth_scale = 0.0
        self.intrinsics: CameraIntrinsics | None = None
        self.restarts = 0
        self.timeouts = 0

    # Lifecycle

    def connect(self) -> None:
        if self._thread is not None:
            return
        self._pipeline = self._start()
        self._stop.clear()
        self._fault = None
        self._thread = threading.Thread(target=self._capture, name="realsense-capture", daemon=True)
        self._thread.start()

    def disconnect(self) -> None:
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        thread.join()
        self._stop_pipeline()
        with self._cond:
            self._latest = None

    @property
    def is_connected(self) -> bool:
        return self._thread is not None and self._pipeline is not None

    # Reads

    def read(self, timeout: float | None = None) -> RgbdFrame:
        timeout = self.config.frame_timeout_s if timeout is None else timeout
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                self._check_connected()
                if self._sequence > self._read_sequence and self._latest is not None:
                    self._read_sequence = self._sequence
                    return self._latest
                left = deadline - time.monotonic()
                if left <= 0:
                    why = f" ({self._fault})" if self._fault else ""
                    raise CameraTimeoutError(f"RealSense: no frame within {timeout:.3f} s{why}")
                self._cond.wait(left)

    def read_latest(self, max_age: float) -> RgbdFrame:
        with self._cond:
            self._check_connected()
            frame = self._latest
        if frame is None:
            raise StaleFrameError("RealSense: no frame received yet")
        age = frame.age()
        if age > max_age:
            raise StaleFrameError(f"RealSense: newest frame is {age:.3f} s old (limit {max_age:.3f} s)")
        return frame

    def _check_connected(self) -> None:
        if self._thread is None:
            raise CameraNotConnectedError("RealSense: not connected")

    # The pipeline

    def _what(self) -> str:
        if self.playback is not None:
            return f"recording {self.playback}"
        return f"camera {self.config.serial}" if self.config.serial else "the first RealSense camera"

    def _start(self) -> rs.pipeline:
        """Start streaming; CameraNotConnectedError naming the device when it cannot."""
        cfg = rs.config()
        if self.playback is not None:
            if not self.playback.is_file():
                raise CameraNotConnectedError(f"RealSense: {self.playback}: no such recording")
            cfg.enable_device_from_file(str(self.playback), repeat_playback=False)
        elif self.config.serial:
            cfg.enable_device(self.config.serial)
        c = self.config
        cfg.enable_stream(rs.stream.depth, c.width, c.height, rs.format.z16, c.fps)
        cfg.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(cfg)
        except RuntimeError as exc:
            raise CameraNotConnectedError(
                f"RealSense: cannot stream {c.width}x{c.height} at {c.fps} fps from {self._what()}: {exc}"
            ) from None
        try:
            device = profile.get_device()
            if self.playback is not None:
                device.as_playback().set_real_time(self.real_time)
            self._device_serial = device.get_info(rs.camera_info.serial_number)
            self.depth_scale = float(device.first_depth_sensor().get_depth_scale())
            colour = profile.get_stream(rs.stream.color).as_video_stream_profile()
            self.intrinsics = intrinsics_from_rs(colour.get_intrinsics())
        except (RuntimeError, CameraError):
            pipeline.stop()
            raise
        log.info("RealSense: streaming from %s (serial %s)", self._what(), self._device_serial)
        return pipeline

    def _stop_pipeline(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError as exc:  # already stopped by a failed restart
                log.debug("RealSense: stop: %s", exc)

    def _capture(self) -> None:
        """The capture thread: newest frame in, failures counted, the pipeline restarted when stuck."""
        last_frame = time.monotonic()
        failures = 0
        while not self._stop.is_set():
            pipeline = self._pipeline
            if pipeline is None:
                self._restart()
                last_frame, failures = time.monotonic(), 0
                continue
            ok, frames = pipeline.try_wait_for_frames(int(_POLL_S * 1000))
            now = time.monotonic()
            if not ok:
                if now - last_frame > self.config.frame_timeout_s * (failures + 1):
                    failures += 1
                    self.timeouts += 1
                    if failures >= self.config.reset_after_failures:
                        log.warning("RealSense: %d timeouts in a row: restarting %s", failures, self._what())
                        self._stop_pipeline()
                continue
            frame = self._to_frame(frames, now)
            if frame is None or (self._latest is not None and frame.frame_number == self._latest.frame_number):
                continue  # a frameset completed by a late depth frame repeats the colour frame: not new
            last_frame, failures = now, 0
            with self._cond:
                self._latest = frame
                self._sequence += 1
                self._fault = None
                self._cond.notify_all()

    def _to_frame(self, frames: rs.composite_frame, received_at: float) -> RgbdFrame | None:
        aligned = self._align.process(frames)
        depth, colour = aligned.get_depth_frame(), aligned.get_color_frame()
        if not depth or not colour or self.intrinsics is None:
            return None
        return RgbdFrame(
            color=np.array(colour.get_data(), dtype=np.uint8, copy=True),
            depth=np.array(depth.get_data(), dtype=np.uint16, copy=True),
            depth_scale=self.depth_scale,
            intrinsics=self.intrinsics,
            timestamp_ms=float(colour.get_timestamp()),
            frame_number=int(colour.get_frame_number()),
            received_at=received_at,
        )

    def _restart(self) -> None:
        """Reset a live camera's USB device, then start the pipeline again, pausing longer after each failure."""
        pause = _RETRY_S[0]
        while not self._stop.is_set():
            self.restarts += 1
            try:
                if self.playback is None:
                    self._reset_usb()
                self._pipeline = self._start()
                return
            except (CameraError, RuntimeError) as exc:
                with self._cond:
                    self._fault = f"restart failed: {exc}"
                log.error("RealSense: %s; retrying in %.1f s", self._fault, pause)
                self._stop.wait(pause)
                pause = min(2.0 * pause, _RETRY_S[1])

    def _reset_usb(self) -> None:
        """`hardware_reset` the camera and wait for it to come back on the bus."""
        serial = self._device_serial
        for device in rs.context().query_devices():
            if not serial or device.get_info(rs.camera_info.serial_number) == serial:
                device.hardware_reset()
                break
        deadline = time.monotonic() + _REENUMERATE_S
        self._stop.wait(1.0)  # the reset camera drops off the bus first
        while time.monotonic() < deadline and not self._stop.is_set():
            if any(
                not serial or d.get_info(rs.camera_info.serial_number) == serial for d in rs.context().query_devices()
            ):
                return
            self._stop.wait(0.25)
        raise CameraNotConnectedError(f"RealSense: camera {serial} did not come back after a USB reset")
