"""The camera contract: aligned RGB-D frames with device timestamps, and how a camera fails.

Every camera (the RealSense driver, the simulated D415) delivers `RgbdFrame`s whose depth image is
aligned to the colour image, so one set of colour intrinsics maps any pixel of either to a ray. A frame
carries the device's timestamp and counter (to see drops and order) and the host's monotonic receive
time (to judge staleness: `read_latest(max_age)` refuses old frames rather than acting on them).
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from harvestd.errors import HarvestdError

DistortionModel = Literal["none", "brown_conrady", "inverse_brown_conrady", "modified_brown_conrady"]
DISTORTION_MODELS: tuple[DistortionModel, ...] = (
    "none",
    "brown_conrady",
    "inverse_brown_conrady",
    "modified_brown_conrady",
)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics with librealsense's distortion models and coefficient order.

    Pixel (0, 0) is the centre of the top-left pixel. `coeffs` are (k1, k2, p1, p2, k3).
    """

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: DistortionModel = "none"
    coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.model not in DISTORTION_MODELS:
            raise ValueError(f"unknown distortion model {self.model!r}: expected one of {', '.join(DISTORTION_MODELS)}")
        if len(self.coeffs) != 5:
            raise ValueError(f"distortion needs 5 coefficients (k1, k2, p1, p2, k3), got {len(self.coeffs)}")

    @property
    def matrix(self) -> NDArray[np.float64]:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.ppx], [0.0, self.fy, self.ppy], [0.0, 0.0, 1.0]])

    def to_json(self) -> dict[str, Any]:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "ppx": self.ppx,
            "ppy": self.ppy,
            "model": self.model,
            "coeffs": list(self.coeffs),
        }


@dataclass(frozen=True, eq=False)
class RgbdFrame:
    """One colour image and the depth image aligned to it."""

    color: NDArray[np.uint8]  # (H, W, 3) RGB
    depth: NDArray[np.uint16]  # (H, W), 0 = no depth
    depth_scale: float  # metres per depth unit
    intrinsics: CameraIntrinsics  # of the colour image (and so of the aligned depth)
    timestamp_ms: float  # device clock
    frame_number: int  # device counter
    received_at: float  # host time.monotonic() when the frame arrived

    def __post_init__(self) -> None:
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.color.shape != (h, w, 3) or self.color.dtype != np.uint8:
            raise ValueError(f"colour must be ({h}, {w}, 3) uint8, got {self.color.shape} {self.color.dtype}")
        if self.depth.shape != (h, w) or self.depth.dtype != np.uint16:
            raise ValueError(f"depth must be ({h}, {w}) uint16, got {self.depth.shape} {self.depth.dtype}")

    def depth_m(self) -> NDArray[np.float32]:
        """Depth in metres, 0 where there is none."""
        return self.depth.astype(np.float32) * np.float32(self.depth_scale)

    def age(self, now: float | None = None) -> float:
        """Seconds since the host received the frame."""
        return (time.monotonic() if now is None else now) - self.received_at


class CameraError(HarvestdError):
    """The camera failed: no device, no frames, or frames unfit to act on."""


class CameraNotConnectedError(CameraError):
    """The camera is not connected (never was, was disconnected, or could not be opened)."""


class CameraTimeoutError(CameraError):
    """No frame arrived within the timeout."""


class StaleFrameError(CameraError):
    """The newest frame is older than the caller accepts."""


class Camera(abc.ABC):
    """An RGB-D camera with explicit lifecycle: connect, read, disconnect."""

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the device and start streaming; raises CameraNotConnectedError when it cannot."""

    @abc.abstractmethod
    def disconnect(self) -> None:
        """Stop streaming and release the device. Safe to call twice."""

    @property
    @abc.abstractmethod
    def is_connected(self) -> bool: ...

    @abc.abstractmethod
    def read(self, timeout: float | None = None) -> RgbdFrame:
        """Block until the next new frame; CameraTimeoutError after `timeout` seconds without one
        (None: the configured `camera.frame_timeout_s`)."""

    @abc.abstractmethod
    def read_latest(self, max_age: float) -> RgbdFrame:
        """The newest frame without waiting; StaleFrameError when it is older than `max_age` seconds."""

    def __enter__(self) -> Camera:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()
