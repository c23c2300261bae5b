"""The detector's geometry and plumbing: letterbox, grid decoding, NMS, output layouts, weight files, training."""

from __future__ import annotations

import ast
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from harvestd.config import DetectorConfig
from harvestd.errors import HarvestdError
from harvestd.vision.boxes import Letterbox, batched_nms, box_iou, nms
from harvestd.vision.detector import Detection, Detector, RawModel, parse_output
from harvestd.vision.labelled import LabelledImage, letterbox_sample
from harvestd.vision.model_io import save_weights
from harvestd.vision.training import Augmentation, assign_targets, augment, to_batch, yolo_loss
from harvestd.vision.yolo import STRIDE, YoloArch, YoloExport, YoloNet, decode_grid, fuse_batchnorm

CLASSES = ("ripe_truss", "unripe_truss", "pick_point")


# --- letterbox -------------------------------------------------------------------------------------------------


def test_letterbox_of_a_640x480_frame_scales_by_half_and_pads_top_and_bottom() -> None:
    lb = Letterbox.fit(640, 480, 320)
    assert (lb.scale_x, lb.scale_y, lb.pad_x, lb.pad_y) == (0.5, 0.5, 0, 40)
    image = np.zeros((480, 640, 3), np.uint8)
    out = lb.apply(image)
    assert out.shape == (320, 320, 3)
    assert (out[:40] == 114).all() and (out[280:] == 114).all() and (out[40:280] == 0).all()


def test_letterbox_maps_a_drawn_box_onto_its_resized_pixels_and_back() -> None:
    image = np.zeros((480, 640, 3), np.uint8)
    cv2.rectangle(image, (100, 200), (299, 279), (255, 255, 255), -1)  # pixels 100..299 x 200..279
    lb = Letterbox.fit(640, 480, 320)
    out = lb.apply(image)
    ys, xs = np.nonzero(out[..., 0] > 127)
    # Pixel-centre convention: source pixels 100..299 cover [99.5, 299.5]; at half scale that is [49.5, 149.5].
    edges = lb.to_input(np.array([99.5, 199.5, 299.5, 279.5]))
    np.testing.assert_allclose(edges, [49.5, 139.5, 149.5, 179.5])
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (50, 149, 140, 179)
    np.testing.assert_allclose(lb.to_source(edges), [99.5, 199.5, 299.5, 279.5])


@pytest.mark.parametrize(
    ("width", "height", "size"), [(640, 480, 320), (480, 640, 320), (1280, 720, 416), (333, 251, 256)]
)
def test_letterbox_inverse_is_exact(width: int, height: int, size: int) -> None:
    lb = Letterbox.fit(width, height, size)
    points = np.random.default_rng(0).uniform(0, min(width, height), size=(50, 4))
    np.testing.assert_allclose(lb.to_source(lb.to_input(points)), points, atol=1e-9)
    assert lb.apply(np.zeros((height, width, 3), np.uint8)).shape == (size, size, 3)


# --- grid decoding and NMS -------------------------------------------------------------------------------------


def test_grid_decoding_of_a_hand_built_prediction() -> None:
    raw = torch.full((1, 5 + 3, 4, 5), -20.0)  # everything off, zero offsets would sit at the cell's centre + 0.5
    raw[0, :4] = 0.0
    # Cell (row 2, col 3): centre offset 0.5 cell (sigmoid(0) * 2 - 0.5), size exp(log 3) = 3 cells, class 2.
    raw[0, 2:4, 2, 3] = float(np.log(3.0))
    raw[0, 4, 2, 3] = 20.0
    raw[0, 5 + 2, 2, 3] = 20.0
    out = decode_grid(raw)
    assert out.shape == (1, 20, 8)
    row = out[0, 2 * 5 + 3]
    np.testing.assert_allclose(
        row[:4].numpy(), [(3 + 0.5) * STRIDE, (2 + 0.5) * STRIDE, 3 * STRIDE, 3 * STRIDE], rtol=1e-5
    )
    np.testing.assert_allclose(row[4:].numpy(), [1, 0, 0, 1], atol=1e-6)
    # Extreme offsets reach -0.5 and +1.5 cells: a box can be learnt by a neighbour cell.
    raw[0, 0, 0, 0], raw[0, 1, 0, 0] = -50.0, 50.0
    first = decode_grid(raw)[0, 0]
    np.testing.assert_allclose(first[:2].numpy(), [-0.5 * STRIDE, 1.5 * STRIDE], atol=1e-4)


def test_export_module_equals_decode_grid_of_the_network() -> None:
    net = YoloNet(3).eval()
    images = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        expected = decode_grid(net(images))
        exported = YoloExport(net, 64)(images)
        fused = YoloExport(fuse_batchnorm(net), 64)(images)
    torch.testing.assert_close(exported, expected)
    torch.testing.assert_close(fused, expected, rtol=1e-3, atol=1e-3)


def test_nms_keeps_the_best_of_each_overlapping_group() -> None:
    boxes = np.array(
        [
            [0, 0, 10, 10],  # group A, second best
            [1, 1, 11, 11],  # group A, best (IoU with the first 0.68)
            [50, 50, 60, 60],  # alone
            [0, 0, 10, 5.5],  # inside group A's box but IoU 0.55 with the first, 0.37 with the best
        ],
        dtype=float,
    )
    scores = np.array([0.8, 0.9, 0.3, 0.7])
    assert box_iou(boxes[:1], boxes[1:2])[0, 0] == pytest.approx(81 / 119)
    assert nms(boxes, scores, 0.5).tolist() == [1, 3, 2]
    assert nms(boxes, scores, 0.3).tolist() == [1, 2]
    # Per class: a box of another class is never suppressed.
    assert sorted(batched_nms(boxes, scores, np.array([0, 1, 0, 1]), 0.5).tolist()) == [0, 1, 2, 3]
    assert batched_nms(np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.intp), 0.5).size == 0


# --- pre/post-processing around a model ------------------------------------------------------------------------


def _drawn_scene() -> tuple[np.ndarray, list[tuple[int, tuple[int, int, int, int]]]]:
    """A 640x480 image with filled rectangles whose colour channel encodes the class."""
    image = np.full((480, 640, 3), 30, np.uint8)
    boxes = [(0, (100, 120, 219, 299)), (1, (400, 60, 559, 199)), (2, (150, 100, 165, 115))]
    colours = {0: (255, 0, 0), 1: (0, 255, 0), 2: (0, 0, 255)}
    for cls, (x0, y0, x1, y1) in boxes:
        cv2.rectangle(image, (x0, y0), (x1, y1), colours[cls], -1)
    return image, boxes


def _segmenting_model(layout: str, duplicates: bool = True) -> RawModel:
    """A stand-in network that finds the rectangles in the letterboxed input and reports them as a YOLO export
    would, so the detector's own letterbox, layout parsing, NMS and inverse mapping are what is tested."""

    def run(image: np.ndarray) -> np.ndarray:
        rows = []
        for cls in range(3):
            mask = (image[..., cls] > 200) & (image[..., [c for c in range(3) if c != cls]].max(-1) < 100)
            count, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8))
            for x, y, w, h, _ in stats[1:count]:
                # Pixel-centre convention: pixels x..x+w-1 span [x - 0.5, x + w - 0.5].
                box = [x - 0.5 + w / 2, y - 0.5 + h / 2, float(w), float(h)]
                probs = [0.0, 0.0, 0.0]
                probs[cls] = 0.95
                rows.append([*box, 0.9, *probs])
                if duplicates:
                    rows.append([box[0] + 1, box[1], box[2], box[3], 0.8, *probs])
        rows += [[10, 10, 5, 5, 0.1, 0.2, 0.2, 0.2]] * 50  # candidates below the score threshold
        out = np.asarray(rows, np.float32)[None]
        if layout == "v8":
            out = np.concatenate([out[..., :4], out[..., 4:5] * out[..., 5:]], -1).transpose(0, 2, 1)
        return out

    return run


@pytest.mark.parametrize("layout", ["v5", "v8"])
def test_detector_returns_drawn_boxes_at_their_image_pixels(layout: str) -> None:
    image, truth = _drawn_scene()
    detector = Detector(_segmenting_model(layout), DetectorConfig(), source="drawn")
    detections = detector.detect(image)
    assert len(detections) == 3  # duplicates suppressed, the weak box dropped
    for cls, (x0, y0, x1, y1) in truth:
        (found,) = [d for d in detections if d.class_name == CLASSES[cls]]
        # At half scale a source edge lands on the resized grid within a pixel.
        np.testing.assert_allclose(found.box, [x0 - 0.5, y0 - 0.5, x1 + 0.5, y1 + 0.5], atol=1.0)
        assert found.score == pytest.approx(0.9 * 0.95, abs=1e-6)
    pick = next(d for d in detections if d.class_name == "pick_point")
    np.testing.assert_allclose(pick.centre, (157.5, 107.5), atol=0.75)


def test_pick_points_count_only_inside_a_ripe_truss() -> None:
    detector = Detector(_segmenting_model("v5"), DetectorConfig(), source="drawn")
    ripe = Detection("ripe_truss", 0.9, (100, 100, 200, 300))
    unripe = Detection("unripe_truss", 0.9, (300, 100, 400, 300))
    lower_ripe = Detection("ripe_truss", 0.9, (290, 160, 420, 400))  # overlaps the unripe truss below its top
    picks = (
        Detection("pick_point", 0.8, (145, 100, 155, 110)),  # top of the ripe truss
        Detection("pick_point", 0.7, (345, 102, 355, 112)),  # top of the unripe truss
        Detection("pick_point", 0.6, (345, 158, 355, 168)),  # top of the lower ripe truss, inside the unripe box
        Detection("pick_point", 0.5, (600, 10, 610, 20)),  # in no truss
    )
    targets = detector.ripe_pick_points((ripe, unripe, lower_ripe, *picks))
    assert [t.score for t in targets] == [0.8, 0.6]


def test_parse_output_rejects_a_layout_that_does_not_fit_the_classes() -> None:
    with pytest.raises(ValueError, match=r"\[1, N, 8\] or \[1, 7, N\]"):
        parse_output(np.zeros((1, 100, 10), np.float32), 3)
    boxes, scores, classes = parse_output(np.zeros((7, 50), np.float32), 3)
    assert boxes.shape == (50, 4) and scores.shape == (50,) and classes.shape == (50,)


# --- weight files ----------------------------------------------------------------------------------------------


def test_missing_and_malformed_weight_files_name_the_file(tmp_path: Path) -> None:
    missing = tmp_path / "nothing.pt"
    with pytest.raises(HarvestdError, match=r"nothing\.pt: no such file"):
        Detector.from_config(DetectorConfig(weights=str(missing)))
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a model")
    with pytest.raises(HarvestdError, match=r"garbage\.pt: not a readable harvestd weight file"):
        Detector.from_config(DetectorConfig(weights=str(garbage)))
    foreign = tmp_path / "foreign.pt"
    torch.save({"some": "dict"}, foreign)
    with pytest.raises(HarvestdError, match=r"foreign\.pt: not a harvestd weight file"):
        Detector.from_config(DetectorConfig(weights=str(foreign)))
    bad_onnx = tmp_path / "bad.onnx"
    bad_onnx.write_bytes(b"\x08\x07garbage")
    with pytest.raises(HarvestdError, match=r"bad\.onnx: not a readable ONNX model"):
        Detector.from_config(DetectorConfig(weights=str(bad_onnx)))
    bad_script = tmp_path / "bad.torchscript"
    bad_script.write_bytes(b"PK\x03\x04broken")
    with pytest.raises(HarvestdError, match=r"bad\.torchscript: not a readable TorchScript model"):
        Detector.from_config(DetectorConfig(weights=str(bad_script)))
    unknown = tmp_path / "model.bin"
    unknown.write_bytes(b"x")
    with pytest.raises(HarvestdError, match=r"model\.bin: cannot tell the format"):
        Detector.from_config(DetectorConfig(weights=str(unknown)))


def test_weights_with_other_classes_or_output_are_refused(tmp_path: Path) -> None:
    small = YoloArch(widths=(4, 4, 4, 4, 4), neck=4)
    two_classes = tmp_path / "two.pt"
    save_weights(YoloNet(2, small), two_classes, ("a", "b"), 64, recipe={})
    with pytest.raises(HarvestdError, match=r"two\.pt: the model has 2 classes"):
        Detector.from_config(DetectorConfig(weights=str(two_classes), input_size=64))
    wrong_output = tmp_path / "wrong.torchscript"
    torch.jit.trace(torch.nn.Conv2d(3, 2, 1), torch.zeros(1, 3, 64, 64)).save(str(wrong_output))
    with pytest.raises(HarvestdError, match=r"wrong\.torchscript: model output has shape \[1, 2, 64, 64\]"):
        Detector.from_config(DetectorConfig(weights=str(wrong_output), input_size=64))
    three = tmp_path / "three.pt"
    save_weights(YoloNet(3, small), three, CLASSES, 64, recipe={})
    with pytest.raises(HarvestdError, match=r"detector.input_size: 80 is not a multiple of 32"):
        Detector.from_config(DetectorConfig(weights=str(three), input_size=80))


# --- training pieces -------------------------------------------------------------------------------------------


def _synthetic_sample(seed: int) -> LabelledImage:
    rng = np.random.default_rng(seed)
    image = np.full((480, 640, 3), (50, 80, 40), np.uint8)
    boxes, classes = [], []
    for _ in range(3):
        cx, cy = rng.uniform(100, 540), rng.uniform(60, 300)
        ripe = bool(rng.random() < 0.5)
        cv2.circle(image, (int(cx), int(cy + 60)), 45, (210, 40, 30) if ripe else (90, 170, 60), -1)
        cv2.line(image, (int(cx), int(cy)), (int(cx), int(cy + 20)), (110, 150, 60), 4)
        boxes += [[cx - 46, cy, cx + 46, cy + 106], [cx - 8, cy - 8, cx + 8, cy + 8]]
        classes += [0 if ripe else 1, 2]
    return LabelledImage(image, np.array(boxes), np.array(classes))


def test_augmentation_moves_boxes_with_the_pixels() -> None:
    sample = letterbox_sample(_synthetic_sample(1), 320)
    rng = np.random.default_rng(3)
    plain = Augmentation(brightness=0, contrast=0, saturation=0, hue_deg=0, channel_gain=0, noise_sigma=0)
    for _ in range(10):
        out = augment(sample, (320, 288), rng, plain)
        assert out.image.shape == (288, 320, 3)
        for box, cls in zip(out.boxes, out.classes, strict=True):
            if cls == 0:  # a ripe truss: its disc is red, centred 60 (scaled) px below the pick point
                x0, y0, x1, y1 = np.round(box).astype(int)
                patch = out.image[max(y0, 0) : y1, max(x0, 0) : x1]
                assert (patch[..., 0] > 150).mean() > 0.3


def test_target_assignment_gives_contested_cells_to_the_smaller_box() -> None:
    truss = np.array([[40.0, 40.0, 120.0, 120.0]])  # centre (80, 80): cell (10, 10)
    pick = np.array([[76.0, 76.0, 84.0, 84.0]])  # same centre
    sample = LabelledImage(np.zeros((160, 160, 3), np.uint8), np.concatenate([truss, pick]), np.array([0, 2]))
    targets = assign_targets([sample], (20, 20))
    cells = {(int(r), int(c)): int(k) for r, c, k in zip(targets.row, targets.col, targets.classes, strict=True)}
    assert cells == {(10, 10): 2, (10, 9): 2, (9, 10): 2}


def test_a_few_training_steps_lower_the_loss() -> None:
    torch.manual_seed(0)
    samples = [letterbox_sample(_synthetic_sample(s), 320) for s in range(4)]
    net = YoloNet(3, YoloArch(widths=(8, 16, 16, 24, 32), neck=16)).train()
    optimiser = torch.optim.AdamW(net.parameters(), lr=3e-3)
    batch = [augment(s, (320, 256), np.random.default_rng(0), Augmentation(noise_sigma=0)) for s in samples]
    targets = assign_targets(batch, (256 // STRIDE, 320 // STRIDE))
    images = to_batch(batch)
    losses = []
    for _ in range(25):
        loss, _ = yolo_loss(net(images), targets)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


def test_pick_points_a_few_pixels_apart_are_one_cutting_point() -> None:
    def model(image: np.ndarray) -> np.ndarray:
        rows = [
            [100, 100, 10, 10, 0.9, 0, 0, 1.0],
            [104, 100, 10, 10, 0.8, 0, 0, 1.0],
            [130, 100, 10, 10, 0.7, 0, 0, 1.0],
        ]
        return np.asarray(rows + [[0, 0, 1, 1, 0, 0, 0, 0]] * 20, np.float32)[None]

    detections = Detector(model, DetectorConfig(), source="hand-made").detect(np.zeros((320, 320, 3), np.uint8))
    assert box_iou(np.array([[95, 95, 105, 105]]), np.array([[99, 95, 109, 105]]))[0, 0] < 0.5  # NMS keeps both
    assert [d.centre for d in detections] == [(100.0, 100.0), (130.0, 100.0)]


def test_vision_takes_labelled_images_and_never_imports_the_simulator() -> None:
    vision = Path(__file__).parents[1] / "harvestd" / "vision"
    for module in vision.glob("*.py"):
        for node in ast.walk(ast.parse(module.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            assert not any(n.split(".")[0] == "sim_drivers" for n in names), f"{module.name} imports {names}"
