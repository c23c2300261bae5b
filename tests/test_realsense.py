"""The RealSense driver's own pyrealsense2 code path on a recording: simulated D415 frames pushed through a
software device into a .db3, played back through `RealSenseCamera` (a real `rs.pipeline` and `rs.align`)."""

from __future__ import annotations

import dataclasses
import itertools
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from harvestd.config import CameraConfig, Config
from harvestd.drivers.camera import CameraNotConnectedError, CameraTimeoutError, RgbdFrame, StaleFrameError
from harvestd.drivers.realsense import RealSenseCamera
from sim_drivers.d415 import SimulatedD415, d415_intrinsics
from sim_drivers.greenhouse import Greenhouse, generate_greenhouse
from sim_drivers.rs_software import Clip, SoftwareD415, depth_intrinsics, record_clip

GAP_AFTER, GAP_S = 4, 1.0
CAMERA = dataclasses.replace(Config().camera, frame_timeout_s=0.5, reset_after_failures=4)  # outlasts the gap
IMPATIENT = dataclasses.replace(CAMERA, frame_timeout_s=0.25, reset_after_failures=2)


def read_through(camera: RealSenseCamera, last: int) -> list[RgbdFrame]:
    """Frames up to frame number `last`. The driver keeps only the newest frame, so a reader that is slow
    on a loaded machine may skip one: what must hold is the order, not that none is dropped."""
    frames = [camera.read(timeout=3.0)]
    while frames[-1].frame_number < last:
        frames.append(camera.read(timeout=3.0))
    assert frames[-1].frame_number == last
    return frames


@pytest.fixture(scope="module")
def greenhouse() -> Greenhouse:
    return generate_greenhouse(2)


@pytest.fixture(scope="module")
def clip(greenhouse: Greenhouse, tmp_path_factory: pytest.TempPathFactory) -> Clip:
    path = tmp_path_factory.mktemp("realsense") / "clip.db3"
    return record_clip(path, greenhouse, CAMERA, frames=8, seed=5, gap_after=GAP_AFTER, gap_s=GAP_S)


@pytest.fixture
def camera(clip: Clip) -> Iterator[RealSenseCamera]:
    cam = RealSenseCamera(CAMERA, playback=clip.path)
    cam.connect()
    yield cam
    cam.disconnect()


def test_intrinsics_and_depth_scale_come_from_the_device(camera: RealSenseCamera, clip: Clip) -> None:
    assert camera.depth_scale == pytest.approx(0.001)
    intr, expected = camera.intrinsics, clip.color_intrinsics
    assert intr is not None and (intr.width, intr.height, intr.model) == (
        expected.width,
        expected.height,
        expected.model,
    )
    np.testing.assert_allclose(
        [intr.fx, intr.fy, intr.ppx, intr.ppy, *intr.coeffs],
        [expected.fx, expected.fy, expected.ppx, expected.ppy, *expected.coeffs],
        rtol=1e-6,
    )
    assert expected != depth_intrinsics(), "the depth stream has its own intrinsics"
    frame = camera.read(timeout=2.0)
    assert frame.intrinsics == intr and frame.depth_scale == camera.depth_scale
    assert frame.color.shape == (480, 640, 3) and frame.depth.shape == (480, 640)


def test_frames_arrive_in_order_with_device_timestamps_and_depth_aligned_to_colour(
    camera: RealSenseCamera, clip: Clip, greenhouse: Greenhouse
) -> None:
    frames = read_through(camera, GAP_AFTER - 1)
    numbers = [f.frame_number for f in frames]
    assert numbers == sorted(set(numbers)) and len(frames) >= GAP_AFTER - 1
    np.testing.assert_allclose([f.timestamp_ms for f in frames], [clip.timestamps_ms[n] for n in numbers], atol=1e-3)
    assert all(a.received_at < b.received_at for a, b in itertools.pairwise(frames))
    # The recording's depth was rendered from the depth imager, 15 mm aside; after rs.align it must match the
    # colour camera's own view of the scene.
    truth = SimulatedD415(greenhouse, CAMERA, intrinsics=d415_intrinsics()).render().depth
    depth = frames[-1].depth_m()
    near = (truth > 0.3) & (truth < 1.2)
    both = near & (depth > 0)
    assert both.sum() > 0.8 * near.sum()
    assert np.median(np.abs(depth[both] - truth[both])) < 0.003
    color = SimulatedD415(greenhouse, CAMERA).render().color.astype(int)
    assert np.abs(frames[-1].color.astype(int) - color).mean() < 3.0


def test_a_pause_or_the_end_of_the_stream_times_out(camera: RealSenseCamera, clip: Clip) -> None:
    last = read_through(camera, GAP_AFTER - 1)[-1]
    with pytest.raises(CameraTimeoutError, match=r"no frame within 0\.400 s"):
        camera.read(timeout=0.4)
    resumed = camera.read(timeout=3.0)  # the first frame after the pause, or the next if the reader was slow
    assert resumed.frame_number in (GAP_AFTER, GAP_AFTER + 1)
    assert resumed.timestamp_ms == pytest.approx(clip.timestamps_ms[resumed.frame_number], abs=1e-3)
    assert resumed.timestamp_ms - last.timestamp_ms > GAP_S * 1000.0
    read_through(camera, clip.frames - 1)
    with pytest.raises(CameraTimeoutError):  # the recording is over
        camera.read(timeout=0.4)
    assert camera.restarts == 0


def test_read_latest_refuses_stale_frames(camera: RealSenseCamera) -> None:
    read_through(camera, GAP_AFTER - 1)
    fresh = camera.read_latest(max_age=1.0)
    assert fresh.frame_number == GAP_AFTER - 1
    time.sleep(0.35)  # inside the recorded pause: nothing newer comes
    with pytest.raises(StaleFrameError, match="old"):
        camera.read_latest(max_age=0.3)
    assert camera.read_latest(max_age=5.0) is fresh


def test_a_long_pause_makes_the_driver_restart_the_stream(clip: Clip) -> None:
    camera = RealSenseCamera(IMPATIENT, playback=clip.path)
    camera.connect()
    try:
        read_through(camera, GAP_AFTER - 1)
        with pytest.raises(CameraTimeoutError):  # the recorded pause outlasts two 0.25 s timeouts
            camera.read(timeout=0.3)
        again = camera.read(timeout=5.0)  # so the driver restarted the pipeline: the recording plays anew
        assert again.frame_number < GAP_AFTER - 1 and again.timestamp_ms < clip.timestamps_ms[GAP_AFTER - 1]
        assert camera.restarts == 1 and camera.timeouts >= IMPATIENT.reset_after_failures
    finally:
        camera.disconnect()


def test_disconnect_stops_the_capture_thread_and_the_pipeline(clip: Clip) -> None:
    camera = RealSenseCamera(CAMERA, playback=clip.path)
    camera.connect()
    camera.read(timeout=2.0)
    assert camera.is_connected
    camera.disconnect()
    assert not camera.is_connected
    assert not any(t.name == "realsense-capture" for t in threading.enumerate())
    with pytest.raises(CameraNotConnectedError):
        camera.read(timeout=0.1)
    with pytest.raises(CameraNotConnectedError):
        camera.read_latest(max_age=1.0)
    camera.disconnect()
    camera.connect()  # and it can start again
    assert camera.read(timeout=2.0).frame_number < GAP_AFTER  # the recording plays from its start again
    camera.disconnect()


def test_missing_recording_or_unavailable_streams_are_clear_errors(clip: Clip, tmp_path: Path) -> None:
    with pytest.raises(CameraNotConnectedError, match=r"nothing\.db3: no such recording"):
        RealSenseCamera(CAMERA, playback=tmp_path / "nothing.db3").connect()
    hd = CameraConfig(width=1280, height=720)
    with pytest.raises(CameraNotConnectedError, match="cannot stream 1280x720 at 30 fps from recording"):
        RealSenseCamera(hd, playback=clip.path).connect()


def test_recordings_must_be_ros2_bags(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"\.db3"):
        SoftwareD415(tmp_path / "x.bag", d415_intrinsics(), depth_intrinsics(), 30, 0.001)
