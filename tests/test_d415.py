"""The simulated D415: rendered geometry against the scene's truth, labels against an independent
projection, the depth error model, device-like streaming and fault injection."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from harvestd.config import Config
from harvestd.drivers.camera import CameraNotConnectedError, CameraTimeoutError, StaleFrameError
from harvestd.vision.deproject import pixel_rays
from sim_drivers.d415 import DEPTH_SCALE, DepthErrorModel, SimulatedD415, d415_intrinsics, truth_labels
from sim_drivers.greenhouse import Greenhouse, generate_greenhouse
from sim_drivers.render import FRUIT_LABEL, PEDUNCLE_LABEL, STEM_LABEL, CameraView, Scene

CONFIG = Config()


class FakeClock:
    """A monotonic clock that only moves when the camera sleeps (or a test says so)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += max(0.0, seconds)


@pytest.fixture(scope="module")
def greenhouse() -> Greenhouse:
    return generate_greenhouse(4)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def camera(greenhouse: Greenhouse, clock: FakeClock) -> SimulatedD415:
    cam = SimulatedD415(greenhouse, CONFIG.camera, seed=1, clock=clock, sleep=clock.sleep)
    cam.connect()
    return cam


def _points(view: CameraView, depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Base-frame points of the masked pixels of a depth image (metres)."""
    rays = pixel_rays(view.intrinsics)[mask]
    z = depth[mask].astype(float)
    cam = np.column_stack((rays * z[:, None], z))
    T = view.base_from_camera
    return cam @ T[:3, :3].T + T[:3, 3]


def test_intrinsics_are_d415_like() -> None:
    intr = d415_intrinsics()
    assert (intr.width, intr.height) == (640, 480)
    assert intr.fx == pytest.approx(615, abs=5) and intr.fy == pytest.approx(615, abs=5)
    assert abs(intr.ppx - 319.5) < 5 and abs(intr.ppy - 239.5) < 5
    assert intr.model == "brown_conrady" and len(intr.coeffs) == 5 and any(intr.coeffs)
    wide = d415_intrinsics(1280, 960)
    assert wide.fx == pytest.approx(2 * intr.fx)


def test_the_default_camera_looks_at_the_pick_band() -> None:
    view = CameraView.looking_at(d415_intrinsics(), (0.30, 0.15, 0.35), (0.0, -0.55, 0.25))
    configured = CameraView.from_config(CONFIG.camera, d415_intrinsics())
    np.testing.assert_allclose(configured.base_from_camera, view.base_from_camera, atol=2e-4)
    labels = truth_labels(generate_greenhouse(0), configured)
    assert sum(lab.pick_visible for lab in labels) >= 4


def test_rendered_surfaces_lie_on_the_true_stems_and_fruits(camera: SimulatedD415, greenhouse: Greenhouse) -> None:
    render = camera.render()
    stem_pixels = 0
    for i, stem in enumerate(greenhouse.stems):
        mask = render.label == STEM_LABEL + i
        if mask.sum() < 50:
            continue
        points = _points(camera.view, render.depth, mask)
        axis, tangent = stem.centre(points[:, 2]), stem.tangent(points[:, 2])
        rel = points - axis
        radial = np.linalg.norm(rel - np.sum(rel * tangent, axis=1, keepdims=True) * tangent, axis=1)
        assert np.percentile(np.abs(radial - stem.radius), 99) < 5e-4
        stem_pixels += int(mask.sum())
    assert stem_pixels > 5000
    for k, truss in greenhouse.present():
        centres, radii = truss.fruit_array()
        mask = render.label == FRUIT_LABEL + k
        if not mask.any():
            continue
        points = _points(camera.view, render.depth, mask)
        gap = np.linalg.norm(points[:, None] - centres[None], axis=2) - radii
        assert np.percentile(np.abs(gap).min(axis=1), 99) < 5e-4


def test_labels_match_an_independent_projection(camera: SimulatedD415, greenhouse: Greenhouse) -> None:
    labels = camera.truth()
    assert {lab.truss_index for lab in labels} <= set(range(len(greenhouse.trusses)))
    assert len(labels) >= 3
    intr, T = camera.view.intrinsics, camera.view.base_from_camera
    rvec, _ = cv2.Rodrigues(T[:3, :3].T)
    tvec = -T[:3, :3].T @ T[:3, 3]
    for lab in labels:
        truss = greenhouse.trusses[lab.truss_index]
        assert lab.class_name == ("ripe_truss" if truss.ripe else "unripe_truss")
        expected, _ = cv2.projectPoints(np.array([truss.pick_point]), rvec, tvec, intr.matrix, np.array(intr.coeffs))
        np.testing.assert_allclose(lab.pick_pixel, expected.ravel(), atol=0.01)
        assert lab.pick_point == truss.pick_point
        assert lab.pick_point_camera[2] > 0.3
        render = camera.render()
        mine = (render.label == FRUIT_LABEL + lab.truss_index) | (render.label == PEDUNCLE_LABEL + lab.truss_index)
        rows, cols = np.nonzero(mine)
        assert lab.visible_pixels == len(rows)
        if lab.box is not None:
            x0, y0, x1, y1 = lab.box
            assert (x0, y0, x1, y1) == (cols.min() - 0.5, rows.min() - 0.5, cols.max() + 0.5, rows.max() + 0.5)
            fx0, fy0, fx1, fy1 = lab.full_box
            assert fx0 <= x0 and fy0 <= y0 and fx1 >= x1 and fy1 >= y1
        if lab.pick_visible:
            u, v = round(lab.pick_pixel[0]), round(lab.pick_pixel[1])
            assert (render.label[v - 1 : v + 2, u - 1 : u + 2] == PEDUNCLE_LABEL + lab.truss_index).any()


def test_visible_fraction_is_the_share_left_by_whatever_is_in_front() -> None:
    view = CameraView.from_config(CONFIG.camera, d415_intrinsics())
    for seed in range(12):
        greenhouse = generate_greenhouse(seed)
        hidden = [lab for lab in truth_labels(greenhouse, view) if lab.visible_fraction < 0.97]
        if hidden:
            break
    else:
        pytest.fail("no truss is partly hidden in 12 scenes")
    for lab in hidden:
        k = lab.truss_index
        others = frozenset(range(len(greenhouse.trusses))) - {k}
        alone = Scene(dataclasses.replace(greenhouse, stems=(), leaves=(), picked=others), view).render()
        unoccluded = (alone.label == FRUIT_LABEL + k) | (alone.label == PEDUNCLE_LABEL + k)
        assert lab.visible_fraction == pytest.approx(lab.visible_pixels / unoccluded.sum())
        rows, cols = np.nonzero(unoccluded)
        assert lab.full_box == (cols.min() - 0.5, rows.min() - 0.5, cols.max() + 0.5, rows.max() + 0.5)


def test_depth_noise_grows_with_range_squared() -> None:
    model = DepthErrorModel(edge_hole=0.0, edge_flying=0.0, dropout=0.0)
    rng = np.random.default_rng(0)
    sigmas = []
    for z in (0.5, 1.5):
        depth = model.apply(np.full((240, 320), z, dtype=np.float32), 615.0, rng).astype(float) * DEPTH_SCALE
        assert abs(depth.mean() - z) < 0.001
        sigmas.append(depth.std())
        assert depth.std() == pytest.approx(model.sigma(z, 615.0), rel=0.15)
    assert sigmas[1] / sigmas[0] == pytest.approx(9.0, rel=0.15)


def test_depth_edges_get_holes_flying_pixels_and_a_stereo_shadow() -> None:
    model = DepthErrorModel(dropout=0.0)
    truth = np.full((200, 300), 2.0, dtype=np.float32)
    truth[50:150, 150:200] = 0.6  # a foreground block
    truth[180:, :20] = 0.1  # nearer than the D415 can see
    measured = model.apply(truth, 615.0, np.random.default_rng(3)).astype(float) * DEPTH_SCALE
    inside = measured[60:140, 160:190]
    assert (inside == 0).mean() < 0.01
    edge = np.concatenate((measured[50:150, 150], measured[50:150, 199], measured[50, 150:200], measured[149, 150:200]))
    assert (edge == 0).mean() > 0.2
    flying = (measured[:170] > 0.7) & (measured[:170] < 1.8)  # between the block and the background
    rows, cols = np.nonzero(flying)
    assert len(rows) > 10
    assert np.all(
        (np.abs(cols - 150) <= 1) | (np.abs(cols - 199) <= 1) | (np.abs(rows - 50) <= 1) | (np.abs(rows - 149) <= 1)
    )
    shadow = round(615.0 * model.baseline * (1 / 0.6 - 1 / 2.0))  # background pixels the second imager cannot see
    assert np.all(measured[60:140, 150 - shadow + 2 : 148] == 0)
    assert (measured[60:140, 150 - shadow - 6 : 150 - shadow - 2] > 0).mean() > 0.95
    assert np.all(measured[185:, :15] == 0)


def test_frames_stream_like_the_device(camera: SimulatedD415, clock: FakeClock) -> None:
    frames = [camera.read(timeout=1.0) for _ in range(4)]
    numbers = [f.frame_number for f in frames]
    assert numbers == sorted(numbers) and len(set(numbers)) == 4 and numbers[1:] == [n + 1 for n in numbers[:-1]]
    period_ms = 1000.0 / CONFIG.camera.fps
    for f in frames:
        assert f.timestamp_ms == pytest.approx(f.frame_number * period_ms)
        assert f.depth.dtype == np.uint16 and f.depth.shape == (480, 640) and f.depth_scale == DEPTH_SCALE
        assert f.color.dtype == np.uint8 and f.color.shape == (480, 640, 3)
        assert f.intrinsics == camera.intrinsics
    clock.now += 1.0  # the reader falls behind: the device went on, frames were dropped
    late = camera.read(timeout=1.0)
    assert late.frame_number >= numbers[-1] + 29
    latest = camera.read_latest(max_age=0.1)
    assert latest.frame_number >= late.frame_number and latest.age(clock()) <= 1.0 / CONFIG.camera.fps


def test_stall_makes_reads_time_out_and_the_latest_frame_stale(camera: SimulatedD415, clock: FakeClock) -> None:
    first = camera.read(timeout=1.0)
    camera.inject_stall(2.0)
    start = clock()
    with pytest.raises(CameraTimeoutError):
        camera.read(timeout=0.5)
    assert clock() - start == pytest.approx(0.5)
    clock.now += 0.3
    with pytest.raises(StaleFrameError, match="old"):
        camera.read_latest(max_age=0.25)
    assert camera.read_latest(max_age=5.0).frame_number <= first.frame_number + 1
    after = camera.read(timeout=3.0)  # the stream comes back when the stall ends
    assert after.frame_number > first.frame_number + 30 and clock() >= start + 2.0


def test_injected_faults(camera: SimulatedD415, clock: FakeClock) -> None:
    camera.inject_timeout(2)
    for _ in range(2):
        start = clock()
        with pytest.raises(CameraTimeoutError):
            camera.read(timeout=0.2)
        assert clock() - start == pytest.approx(0.2)
    assert camera.read(timeout=0.2).depth.any()
    camera.inject_zero_depth(1)
    assert not camera.read(timeout=0.2).depth.any()
    assert camera.read(timeout=0.2).depth.any()
    camera.inject_disconnect()
    assert not camera.is_connected
    with pytest.raises(CameraNotConnectedError):
        camera.read(timeout=0.2)
    with pytest.raises(CameraNotConnectedError):
        camera.read_latest(max_age=1.0)
    camera.connect()
    assert camera.read(timeout=0.2).frame_number == 0  # a new stream: the device counter restarts


def test_read_needs_a_connected_camera(greenhouse: Greenhouse) -> None:
    camera = SimulatedD415(greenhouse, CONFIG.camera)
    with pytest.raises(CameraNotConnectedError, match="not connected"):
        camera.read(timeout=0.1)


def test_a_picked_truss_leaves_the_picture(camera: SimulatedD415) -> None:
    before = camera.truth()
    target = next(lab for lab in before if lab.visible_pixels > 500 and lab.pick_visible)
    camera.remove_truss(target.truss_index)
    assert target.truss_index not in {lab.truss_index for lab in camera.truth()}
    render = camera.render()
    k = target.truss_index
    assert not ((render.label == FRUIT_LABEL + k) | (render.label == PEDUNCLE_LABEL + k)).any()
    frame = camera.read(timeout=1.0)
    u, v = round(target.pick_pixel[0]), round(target.pick_pixel[1])
    behind = frame.depth[v - 2 : v + 3, u - 2 : u + 3].astype(float) * DEPTH_SCALE
    assert np.all((behind == 0) | (behind > target.pick_point_camera[2] + 0.02))
