"""The simulated RealSense D415: aligned colour and depth of the simulated greenhouse, and its truth.

`SimulatedD415` implements the camera contract over a `Greenhouse`. It streams like the device: frame
`k` becomes available at `k / fps` after `connect()`, device timestamps are milliseconds since then,
and the frame counter skips when a reader falls behind. The noise-free image is ray cast once per
state of the world (`remove_truss` changes it) and each frame adds the sensor's errors:

- depth noise growing with range squared (stereo: sigma_z = z^2 * subpixel / (f * baseline)),
- the stereo shadow: background pixels left of a foreground edge that the second imager cannot see,
- holes and flying pixels (depths between the two surfaces) along depth edges, sparse dropouts,
- no depth nearer than 0.16 m or beyond 10 m; invalid pixels are 0; depth units 0.001 m,
- colour sensor noise.

Faults for tests and fault injection: `inject_timeout(n)`, `inject_stall(seconds)` (no new frames, so
`read_latest` turns stale), `inject_stale(n)` (a driver handing back the frame it already delivered),
`inject_zero_depth(n)` and `inject_disconnect()`.

`truth_labels` gives, per truss in view, its class, image boxes, pick pixel and 3-D pick point, and
how much of it is visible, for detector training and tests.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from harvestd.config import CameraConfig
from harvestd.drivers.camera import (
    Camera,
    CameraIntrinsics,
    CameraNotConnectedError,
    CameraTimeoutError,
    RgbdFrame,
    StaleFrameError,
)
from harvestd.vision.deproject import project_points
from sim_drivers.greenhouse import Greenhouse
from sim_drivers.render import FRUIT_LABEL, PEDUNCLE_LABEL, CameraView, Render, Scene

FloatArray = NDArray[np.float64]

DEPTH_SCALE = 0.001
RIPE_CLASS = "ripe_truss"
UNRIPE_CLASS = "unripe_truss"


def d415_intrinsics(width: int = 640, height: int = 480) -> CameraIntrinsics:
    """D415-like colour intrinsics (615 px focal length at 640x480, scaled with the width)."""
    scale = width / 640.0
    return CameraIntrinsics(
        width=width,
        height=height,
        fx=615.3 * scale,
        fy=615.1 * scale,
        ppx=(width - 1) / 2.0 + 0.8 * scale,
        ppy=(height - 1) / 2.0 - 0.6 * scale,
        model="brown_conrady",
        coeffs=(-0.055, 0.065, -0.0005, 0.0006, -0.021),
    )


@dataclass(frozen=True)
class DepthErrorModel:
    """How the D415's depth departs from the truth (defaults: D415 at 640x480, high-accuracy preset)."""

    baseline: float = 0.055  # m between the stereo imagers
    subpixel: float = 0.08  # RMS disparity error, pixels
    min_range: float = 0.16
    max_range: float = 10.0
    edge_jump: float = 0.02  # m (plus 3 % of the range) between neighbours marks a depth edge
    edge_hole: float = 0.35  # probability that an edge pixel has no depth
    edge_flying: float = 0.25  # probability that an edge pixel takes a depth between the two surfaces
    dropout: float = 0.003  # probability of a hole anywhere

    def sigma(self, z: FloatArray | float, focal_px: float) -> FloatArray | float:
        """Standard deviation of a depth reading at range z."""
        return np.asarray(z) ** 2 * self.subpixel / (focal_px * self.baseline)

    def apply(
        self,
        depth: NDArray[np.float32],
        focal_px: float,
        rng: np.random.Generator,
        gaussian: NDArray[np.float32] | None = None,
    ) -> NDArray[np.uint16]:
        """A z16 depth image (units of DEPTH_SCALE) from a true depth image in metres (0 = nothing).

        `gaussian` is a field of standard normal noise of the image's shape (drawn here when None).
        """
        z = depth.astype(np.float32)
        valid = z > 0
        far = np.where(valid, z, np.float32(np.inf))
        if gaussian is None:
            gaussian = rng.standard_normal(z.shape, dtype=np.float32)
        noisy = z + gaussian * (np.float32(self.subpixel / (focal_px * self.baseline)) * z * z)
        holes = ~valid | _stereo_shadow(far, focal_px * self.baseline)
        # Depth edges: where the jump to some 4-neighbour exceeds what noise explains.
        near_nb, far_nb = _neighbour_extremes(far)
        edge = np.flatnonzero(valid & (np.maximum(far_nb - far, far - near_nb) > self.edge_jump + 0.03 * z))
        fate = rng.random(len(edge))
        flat_noisy, flat_holes = noisy.reshape(-1), holes.reshape(-1)
        flat_holes[edge[fate < self.edge_hole]] = True
        flying = edge[(fate >= self.edge_hole) & (fate < self.edge_hole + self.edge_flying)]
        lo, hi = near_nb.reshape(-1)[flying], far_nb.reshape(-1)[flying]
        hi = np.where(np.isfinite(hi), hi, lo)
        flat_noisy[flying] = lo + rng.random(len(flying), dtype=np.float32) * (hi - lo)
        flat_holes[rng.integers(0, z.size, rng.binomial(z.size, self.dropout))] = True
        holes |= (noisy < self.min_range) | (noisy > self.max_range)
        noisy[holes] = 0.0
        return np.rint(noisy * np.float32(1.0 / DEPTH_SCALE)).astype(np.uint16)


class NoiseBank:
    """A few standard normal fields, reused shifted by a random offset each frame: per-pixel noise
    that is uncorrelated between frames for the cost of a copy rather than fresh draws."""

    def __init__(self, shape: tuple[int, ...], rng: np.random.Generator, fields: int = 3) -> None:
        self._fields = rng.standard_normal((fields, *shape), dtype=np.float32)

    def draw(self, rng: np.random.Generator) -> NDArray[np.float32]:
        field = self._fields[rng.integers(len(self._fields))]
        return np.roll(field, (int(rng.integers(field.shape[0])), int(rng.integers(field.shape[1]))), axis=(0, 1))


def _stereo_shadow(depth: NDArray[np.float32], focal_baseline: float) -> NDArray[np.bool_]:
    """Pixels the second imager (to the right) cannot see: some pixel to their right hides them there.

    A pixel at column u and disparity d = f B / z lands at u - d in the other image; it is hidden when a
    pixel further right lands at or left of it (a nearer surface), found with a running minimum.
    """
    h, w = depth.shape
    with np.errstate(divide="ignore"):
        other = np.arange(w, dtype=np.float32)[None, :] - np.float32(focal_baseline) / depth
    right_min = np.minimum.accumulate(other[:, ::-1], axis=1)[:, ::-1]
    beyond = np.full((h, w), np.inf, dtype=np.float32)
    beyond[:, :-1] = right_min[:, 1:]
    return beyond < other - 0.5


def _neighbour_extremes(depth: NDArray[np.float32]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Nearest and farthest depth among each pixel's 4-neighbours (inf where nothing is hit)."""
    padded = np.pad(depth, 1, mode="edge")
    stack = np.stack((padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]))
    return stack.min(axis=0), stack.max(axis=0)


@dataclass(frozen=True)
class TrussLabel:
    """Ground truth of one truss in one image. Boxes are (x0, y0, x1, y1) in pixel coordinates whose
    integers are pixel centres, spanning whole pixels (so a single pixel at (u, v) is u +- 0.5)."""

    truss_index: int
    class_name: str  # RIPE_CLASS or UNRIPE_CLASS
    ripe: bool
    box: tuple[float, float, float, float] | None  # the visible pixels; None if none is visible
    full_box: tuple[float, float, float, float]  # the whole truss as if nothing hid it, clipped to the image
    pick_pixel: tuple[float, float]
    pick_point: tuple[float, float, float]  # base frame
    pick_point_camera: tuple[float, float, float]  # optical frame
    pick_visible: bool  # the pick pixel is in the image and the peduncle itself shows there
    visible_fraction: float  # visible pixels over the pixels the truss would cover unoccluded
    visible_pixels: int


def truth_labels(
    greenhouse: Greenhouse,
    camera: CameraView | CameraConfig,
    render: Render | None = None,
    intrinsics: CameraIntrinsics | None = None,
) -> list[TrussLabel]:
    """Per truss still on the plants with any pixel in view: class, boxes, pick point and visibility."""
    view = camera if isinstance(camera, CameraView) else _view(camera, intrinsics)
    if render is None:
        render = Scene(greenhouse, view).render()
    intr = view.intrinsics
    labels = []
    for k, truss in greenhouse.present():
        silhouette = render.silhouette.get(k)
        if silhouette is None:
            continue
        mine = (render.label == FRUIT_LABEL + k) | (render.label == PEDUNCLE_LABEL + k)
        rows, cols = np.nonzero(mine)
        box = _box(rows, cols) if len(rows) else None
        point_camera = view.to_camera(np.array([truss.pick_point]))[0]
        pick_pixel = project_points(intr, point_camera[None])[0]
        u, v = round(float(pick_pixel[0])), round(float(pick_pixel[1]))
        window = render.label[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2]
        in_image = -0.5 <= pick_pixel[0] < intr.width - 0.5 and -0.5 <= pick_pixel[1] < intr.height - 0.5
        pick_visible = point_camera[2] > 0 and in_image and bool(np.any(window == PEDUNCLE_LABEL + k))
        labels.append(
            TrussLabel(
                truss_index=k,
                class_name=RIPE_CLASS if truss.ripe else UNRIPE_CLASS,
                ripe=truss.ripe,
                box=box,
                full_box=silhouette.box,
                pick_pixel=(float(pick_pixel[0]), float(pick_pixel[1])),
                pick_point=truss.pick_point,
                pick_point_camera=(float(point_camera[0]), float(point_camera[1]), float(point_camera[2])),
                pick_visible=pick_visible,
                visible_fraction=min(1.0, len(rows) / silhouette.pixels),
                visible_pixels=len(rows),
            )
        )
    return labels


def _box(rows: NDArray[np.intp], cols: NDArray[np.intp]) -> tuple[float, float, float, float]:
    return (float(cols.min()) - 0.5, float(rows.min()) - 0.5, float(cols.max()) + 0.5, float(rows.max()) + 0.5)


def _view(camera: CameraConfig, intrinsics: CameraIntrinsics | None) -> CameraView:
    return CameraView.from_config(camera, intrinsics or d415_intrinsics(camera.width, camera.height))


@dataclass
class _Faults:
    timeouts: int = 0
    stale: int = 0
    zero_depth: int = 0
    stall: tuple[float, float] = (-math.inf, -math.inf)  # no frames from, until (host clock)
    disconnected: bool = False


@dataclass
class _Stream:
    started: float
    last_frame: RgbdFrame | None = None


class SimulatedD415(Camera):
    """The camera contract over a simulated greenhouse; thread-safe."""

    def __init__(
        self,
        greenhouse: Greenhouse,
        camera_config: CameraConfig,
        seed: int = 0,
        intrinsics: CameraIntrinsics | None = None,
        errors: DepthErrorModel | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.config = camera_config
        self.view = _view(camera_config, intrinsics)
        self.errors = errors or DepthErrorModel()
        self._greenhouse = greenhouse
        self._rng = np.random.default_rng(seed)
        self._clock, self._sleep = clock, sleep
        self._period = 1.0 / camera_config.fps
        self._lock = threading.RLock()
        self._stream: _Stream | None = None
        self._faults = _Faults()
        self._renders: dict[frozenset[int], tuple[Scene, Render]] = {}
        self._noise: NoiseBank | None = None

    # The world

    @property
    def greenhouse(self) -> Greenhouse:
        return self._greenhouse

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.view.intrinsics

    def remove_truss(self, index: int) -> None:
        """The truss was picked: later frames no longer show it."""
        with self._lock:
            self._greenhouse = self._greenhouse.without_truss(index)

    def render(self) -> Render:
        """The noise-free render of the current world (cached until the world changes)."""
        with self._lock:
            key = self._greenhouse.picked
            if key not in self._renders:
                scene = Scene(self._greenhouse, self.view)
                self._renders[key] = (scene, scene.render())
            return self._renders[key][1]

    def truth(self) -> list[TrussLabel]:
        """Ground-truth labels of the current world as this camera sees it."""
        with self._lock:
            return truth_labels(self._greenhouse, self.view, self.render())

    # Faults

    def inject_timeout(self, count: int = 1) -> None:
        """The next `count` reads wait their whole timeout and fail."""
        with self._lock:
            self._faults.timeouts += count

    def inject_stall(self, seconds: float) -> None:
        """The device delivers no frame for `seconds`: reads time out, `read_latest` goes stale."""
        with self._lock:
            now = self._clock()
            self._faults.stall = (now, now + seconds)

    def inject_stale(self, count: int = 1) -> None:
        """The next `count` reads return the last frame delivered again, with its old receive time."""
        with self._lock:
            self._faults.stale += count

    def inject_zero_depth(self, count: int = 1) -> None:
        """The next `count` frames have no valid depth at all."""
        with self._lock:
            self._faults.zero_depth += count

    def inject_disconnect(self) -> None:
        """The camera drops off the bus until `connect()` is called again."""
        with self._lock:
            self._faults.disconnected = True
            self._stream = None

    # The camera contract

    def connect(self) -> None:
        with self._lock:
            self._faults.disconnected = False
            if self._stream is None:
                self._stream = _Stream(started=self._clock())

    def disconnect(self) -> None:
        with self._lock:
            self._stream = None

    @property
    def is_connected(self) -> bool:
        return self._stream is not None

    def read(self, timeout: float | None = None) -> RgbdFrame:
        timeout = self.config.frame_timeout_s if timeout is None else timeout
        with self._lock:
            stream = self._connected()
            now = self._clock()
            if self._faults.timeouts > 0:
                self._faults.timeouts -= 1
                wait_until = now + timeout
                slot = None
            elif self._faults.stale > 0 and stream.last_frame is not None:
                self._faults.stale -= 1
                return stream.last_frame
            else:
                last = stream.last_frame.frame_number if stream.last_frame else -1
                resume = max(now, self._faults.stall[1]) if now >= self._faults.stall[0] else now
                slot = max(last + 1, math.ceil((resume - stream.started) / self._period))
                wait_until = stream.started + slot * self._period
        if slot is None or wait_until > now + timeout:
            self._sleep(max(0.0, min(wait_until, now + timeout) - self._clock()))
            raise CameraTimeoutError(f"simulated D415: no frame within {timeout:.3f} s")
        self._sleep(max(0.0, wait_until - self._clock()))
        with self._lock:
            return self._capture(self._connected(), slot)

    def read_latest(self, max_age: float) -> RgbdFrame:
        with self._lock:
            stream = self._connected()
            now = self._clock()
            stall_from, stall_until = self._faults.stall
            delivered_until = stall_from if stall_from <= now < stall_until else now
            slot = math.floor((delivered_until - stream.started) / self._period)
            last = stream.last_frame
            if slot >= 0 and (last is None or slot > last.frame_number):
                last = self._capture(stream, slot, arrived=stream.started + slot * self._period)
            if last is None:
                raise StaleFrameError("simulated D415: no frame received yet")
            age = last.age(now)
            if age > max_age:
                raise StaleFrameError(f"simulated D415: newest frame is {age:.3f} s old (limit {max_age:.3f} s)")
            return last

    # Frames

    def _connected(self) -> _Stream:
        if self._faults.disconnected or self._stream is None:
            raise CameraNotConnectedError("simulated D415 is not connected")
        return self._stream

    def _capture(self, stream: _Stream, slot: int, arrived: float | None = None) -> RgbdFrame:
        render = self.render()
        if self._noise is None:
            self._noise = NoiseBank(render.depth.shape, self._rng)
        depth = self.errors.apply(render.depth, self.view.intrinsics.fx, self._rng, self._noise.draw(self._rng))
        if self._faults.zero_depth > 0:
            self._faults.zero_depth -= 1
            depth[:] = 0
        grain = self._rng.integers(-3, 4, render.color.shape, dtype=np.int8)  # sensor noise, sigma 2
        color = np.clip(render.color.astype(np.int16) + grain, 0, 255).astype(np.uint8)
        frame = RgbdFrame(
            color=color,
            depth=depth,
            depth_scale=DEPTH_SCALE,
            intrinsics=self.view.intrinsics,
            timestamp_ms=slot * self._period * 1000.0,
            frame_number=slot,
            received_at=self._clock() if arrived is None else arrived,
        )
        stream.last_frame = frame
        return frame
