"""The shipped detector and the perception pipeline on frames of the simulated D415."""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from harvestd.cli import build_parser
from harvestd.commands import export_detector, train_detector
from harvestd.commands.perceive import MATCH_RADIUS, match_points, visible_ripe_truths
from harvestd.config import Config, DetectorConfig
from harvestd.drivers.camera import RgbdFrame
from harvestd.vision.boxes import Letterbox
from harvestd.vision.detector import Detector, shipped_model_path, shipped_weights_path
from harvestd.vision.labelled import TrainingClasses
from harvestd.vision.model_io import export_onnx, export_torchscript, load_weights
from harvestd.vision.onnx_runtime import onnx_model
from harvestd.vision.perception import perceive_frame
from harvestd.vision.torch_runtime import harvestd_model
from sim_drivers.d415 import SimulatedD415
from sim_drivers.greenhouse import generate_greenhouse
from sim_drivers.training_set import MIN_TRUSS_PIXELS, labelled_frame

SEED = 7  # a benchmark seed: training uses 1000 and up
CONFIG = Config()


@pytest.fixture(scope="module")
def detector() -> Detector:
    return Detector.from_config(CONFIG.detector)


@pytest.fixture(scope="module")
def torch_detector() -> Detector:
    return Detector.from_config(dataclasses.replace(CONFIG.detector, weights=str(shipped_weights_path())))


@pytest.fixture(scope="module")
def camera() -> SimulatedD415:
    camera = SimulatedD415(generate_greenhouse(SEED, CONFIG.scene.trusses, CONFIG), CONFIG.camera, SEED)
    camera.connect()
    return camera


@pytest.fixture(scope="module")
def frame(camera: SimulatedD415) -> RgbdFrame:
    return camera.read(timeout=1.0)


def test_shipped_weights_are_small_and_match_the_default_classes() -> None:
    path = shipped_weights_path()
    assert path.stat().st_size < 5_000_000 and shipped_model_path().stat().st_size < 5_000_000
    assert load_weights(path).class_names == CONFIG.detector.class_names


def test_the_default_detector_runs_the_shipped_onnx_model_without_torch() -> None:
    code = (
        "import sys; from harvestd.config import Config; from harvestd.vision.detector import Detector; "
        "d = Detector.from_config(Config().detector); print(d.source, 'torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.split() == [str(shipped_model_path()), "False"]


def _rendered_inputs(seeds: range) -> list[np.ndarray]:
    """Letterboxed network inputs of rendered frames, as the detector feeds them to its model."""
    inputs = []
    for seed in seeds:
        camera = SimulatedD415(generate_greenhouse(seed, CONFIG.scene.trusses, CONFIG), CONFIG.camera, seed)
        camera.connect()
        color = camera.read(timeout=1.0).color
        inputs.append(Letterbox.fit(color.shape[1], color.shape[0], CONFIG.detector.input_size).apply(color))
    return inputs


def test_onnxruntime_outputs_match_torch_on_rendered_frames() -> None:
    torch_run = harvestd_model(shipped_weights_path(), CONFIG.detector)
    onnx_run = onnx_model(shipped_model_path(), threads=1)
    for image in _rendered_inputs(range(20, 24)):
        ours, theirs = torch_run(image)[0], onnx_run(image)[0]
        assert ours.shape == theirs.shape == ((CONFIG.detector.input_size // 8) ** 2, 8)
        np.testing.assert_allclose(theirs[:, :4], ours[:, :4], atol=0.02)  # box pixels
        np.testing.assert_allclose(theirs[:, 4:], ours[:, 4:], atol=1e-3)  # probabilities
        assert (ours[:, 4] > 0.5).sum() >= 3  # the frame has detections to compare


def test_shipped_onnx_model_is_the_export_of_the_shipped_weights(tmp_path: Path) -> None:
    fresh = tmp_path / "fresh.onnx"
    args = argparse.Namespace(weights=None, output=str(fresh))
    assert export_detector.main(args, CONFIG) == 0
    shipped_run, fresh_run = onnx_model(shipped_model_path(), 1), onnx_model(fresh, 1)
    for image in _rendered_inputs(range(24, 26)):
        np.testing.assert_allclose(fresh_run(image), shipped_run(image), atol=1e-5)


def test_shipped_weights_find_the_ripe_trusses_of_a_rendered_frame(
    detector: Detector, camera: SimulatedD415, frame: RgbdFrame
) -> None:
    labels = camera.truth()
    detections = detector.detect(frame.color)
    ripe_boxes = [d for d in detections if d.class_name == "ripe_truss"]
    visible_ripe = [lb for lb in labels if lb.ripe and lb.box is not None and lb.visible_fraction > 0.5]
    assert visible_ripe, "the test scene should show ripe trusses"
    for label in visible_ripe:
        centre = ((label.box[0] + label.box[2]) / 2, (label.box[1] + label.box[3]) / 2)
        assert any(d.contains(centre) for d in ripe_boxes), f"truss {label.truss_index} not detected"
    for pick in detector.ripe_pick_points(detections):
        pixel_errors = [np.hypot(pick.centre[0] - lb.pick_pixel[0], pick.centre[1] - lb.pick_pixel[1]) for lb in labels]
        assert min(pixel_errors) < 4.0


def test_pipeline_gives_base_frame_pick_points_with_stems(
    detector: Detector, camera: SimulatedD415, frame: RgbdFrame
) -> None:
    result = perceive_frame(frame, detector, CONFIG)
    truths = visible_ripe_truths(camera.truth(), frame.intrinsics.width, frame.intrinsics.height)
    detected = np.array([t.point for t in result.targets])
    matches = match_points(detected, truths, MATCH_RADIUS)
    assert len(matches) >= len(truths) - 1 and len(matches) >= 1
    assert max(m.error_m for m in matches) < 0.012
    assert result.reason is None and result.timestamp_ms == frame.timestamp_ms
    for target in result.targets:
        assert target.cloud.shape[1] == 3 and len(target.cloud) > 100
        assert np.all(np.abs(target.cloud - target.point) <= np.array(CONFIG.environment.crop_half_extent) + 1e-9)
    assert any(target.stems for target in result.targets), "no stems fitted around any pick point"


def test_frames_without_depth_or_detections_give_reasons_not_errors(detector: Detector, frame: RgbdFrame) -> None:
    no_depth = dataclasses.replace(frame, depth=np.zeros_like(frame.depth))
    result = perceive_frame(no_depth, detector, CONFIG, with_stems=False)
    assert not result.targets and result.skipped
    assert "no valid depth" in (result.reason or "")
    blank = dataclasses.replace(frame, color=np.full_like(frame.color, 200))
    empty = perceive_frame(blank, detector, CONFIG)
    assert empty.targets == () and empty.reason == "nothing detected"


@pytest.mark.parametrize("kind", ["torchscript", "onnx"])
def test_exported_model_gives_the_same_detections(
    kind: str, torch_detector: Detector, frame: RgbdFrame, tmp_path: Path
) -> None:
    weights = load_weights(shipped_weights_path())
    path = tmp_path / f"truss.{kind}"
    (export_torchscript if kind == "torchscript" else export_onnx)(weights.net, path, CONFIG.detector.input_size)
    exported = Detector.from_config(dataclasses.replace(CONFIG.detector, weights=str(path)))
    ours, theirs = torch_detector.detect(frame.color), exported.detect(frame.color)
    assert len(ours) == len(theirs) >= 3
    for a, b in zip(ours, theirs, strict=True):
        assert a.class_name == b.class_name
        assert a.score == pytest.approx(b.score, abs=2e-3)
        np.testing.assert_allclose(a.box, b.box, atol=0.25)


def test_training_labels_centre_pick_boxes_on_the_visible_peduncle() -> None:
    classes = TrainingClasses.from_config(CONFIG)
    greenhouse = generate_greenhouse(1000, CONFIG.scene.trusses, CONFIG)
    camera = SimulatedD415(greenhouse, CONFIG.camera, 1000)
    camera.connect()
    frame = camera.read(timeout=1.0)
    labels = camera.truth()
    sample = labelled_frame(frame, labels, classes)
    picks = sample.boxes[sample.classes == classes.pick_point]
    expected = [lb.pick_pixel for lb in labels if lb.pick_visible and lb.visible_pixels >= MIN_TRUSS_PIXELS]
    np.testing.assert_allclose((picks[:, :2] + picks[:, 2:]) / 2, expected)
    assert (sample.classes == classes.ripe).sum() == sum(
        lb.ripe and lb.visible_pixels >= MIN_TRUSS_PIXELS for lb in labels
    )


def test_train_detector_defaults_are_the_recipe_of_the_shipped_weights() -> None:
    args = build_parser().parse_args(["train-detector"])
    assert train_detector.recipe_of(args) == load_weights(shipped_weights_path()).recipe


def test_train_detector_command_writes_loadable_weights(tmp_path: Path) -> None:
    output = tmp_path / "tiny.pt"
    args = argparse.Namespace(frames=2, epochs=1, seed=1000, harder=0.0, output=str(output))
    assert train_detector.main(args, CONFIG) == 0
    assert load_weights(output).class_names == CONFIG.detector.class_names
    assert load_weights(output).recipe == {"frames": 2, "epochs": 1, "seed": 1000, "harder": 0.0}
    for written in (output, output.with_suffix(".onnx")):
        Detector.from_config(DetectorConfig(weights=str(written)))  # loads and passes the output check


def test_perceive_json_is_the_documented_object_with_small_errors() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "harvestd", "perceive", "--seed", str(SEED), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    data = json.loads(out.stdout)
    assert set(data) == {"seed", "truths", "detections"} and data["seed"] == SEED
    assert all(set(d) == {"pick_point", "score"} and len(d["pick_point"]) == 3 for d in data["detections"])
    truths = np.array(data["truths"])
    detected = np.array([d["pick_point"] for d in data["detections"]])
    matches = match_points(detected, truths, MATCH_RADIUS)
    assert len(truths) >= 1 and len(matches) >= len(truths) - 1
    assert np.median([m.error_m for m in matches]) < 0.008
