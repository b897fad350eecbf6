"""The perception pipeline end to end: eight camera images through a YOLOv8-layout ONNX model the test
builds and exports itself, and 3D boxes through the detector model, both into tracked mosaic boxes."""

from pathlib import Path

import numpy as np
import pytest
import torch

from boxplan.model import ModelConfig, PlannerNet
from boxplan.perception.classes import NO_CLASS, NUM_CLASSES, DetClass
from boxplan.perception.detection_model import DetectionModelConfig
from boxplan.perception.detector import COCO_CLASS_MAP, DetectorConfig, YoloV8Detector
from boxplan.perception.mosaic import default_mosaic
from boxplan.perception.pipeline import (
    ImageDetectorConfig,
    PerceptionPipeline,
    detections_from_images,
    place_in_cells,
)
from boxplan.perception.projection import project_boxes
from boxplan.perception.rig import CAMERA_NAMES
from boxplan.planner import Planner
from boxplan.scene.features import FeatureConfig
from boxplan.scene.image_boxes import ClosedLoopTracks, boxes_in_step_frames, sample_rng, window_detections
from boxplan.scene.samples import build_sample
from tests.conftest import straight_scenario

C = NUM_CLASSES
STRIDE = 32
MOSAIC = default_mosaic()


class PatchYolo(torch.nn.Module):
    """YOLOv8's output layout [1, 4 + C, N] with a known answer: anchor n is the STRIDE x STRIDE square
    at grid column n % G, row n // G of the input (G = size / STRIDE), box (cx, cy, w, h) of that square.
    A square painted red-with-green-level (B 0, G 255 k / (C - 1), R 255) scores 1 for class k: score_k =
    clamp(2 (R - B) - 1, 0, 1) * clamp(1 - |G (C - 1) - k|, 0, 1) of the square's mean channels, so black,
    the letterbox's grey and a square less than half painted score 0."""

    def __init__(self, size: int = 640, classes: int = C) -> None:
        super().__init__()
        g = size // STRIDE
        row, col = np.divmod(np.arange(g * g), g)
        boxes = np.stack([(col + 0.5) * STRIDE, (row + 0.5) * STRIDE, np.full(g * g, STRIDE), np.full(g * g, STRIDE)])
        self.register_buffer("boxes", torch.tensor(boxes[None], dtype=torch.float32))
        self.register_buffer("k", torch.arange(classes, dtype=torch.float32).view(1, classes, 1))
        self.levels = float(max(classes - 1, 1))

    def forward(self, images: torch.Tensor) -> torch.Tensor:  # [1, 3, H, W] RGB in [0, 1]
        p = torch.nn.functional.avg_pool2d(images, STRIDE)
        r, g, b = (p[:, i : i + 1].reshape(1, 1, -1) for i in range(3))
        present = torch.clamp(2.0 * (r - b) - 1.0, 0.0, 1.0)
        scores = present * torch.clamp(1.0 - torch.abs(g * self.levels - self.k), 0.0, 1.0)
        return torch.cat([self.boxes, scores], dim=1)


def export(model: torch.nn.Module, path: Path) -> Path:
    # torch 2.13's default exporter (dynamo=True) needs onnxscript; the TorchScript exporter needs only onnx.
    torch.onnx.export(model, (torch.zeros(1, 3, 640, 640),), str(path), input_names=["images"],
                      output_names=["output0"], opset_version=17, dynamo=False)
    return path


@pytest.fixture(scope="module")
def onnx_path(tmp_path_factory) -> Path:
    pytest.importorskip("onnx", reason="exporting the test's model needs onnx (the [dev] extra)")
    return export(PatchYolo(), tmp_path_factory.mktemp("yolo") / "patch_yolov8.onnx")


def colour(cls: int) -> tuple[int, int, int]:
    """BGR of class `cls` for PatchYolo."""
    return 0, round(255 * cls / (C - 1)), 255


def blank_images() -> dict[str, np.ndarray]:
    return {c.name: np.zeros((c.height, c.width, 3), np.uint8) for c in MOSAIC.rig.cameras}


def paint_mosaic_square(images: dict[str, np.ndarray], x0: int, y0: int, cls: int) -> None:
    """Paint the camera pixels that the mosaic's STRIDE square at (x0, y0) is stitched from, cell by cell
    (a square across a cell edge is painted in both cameras), one camera pixel beyond its edges so that
    the resized square is wholly painted."""
    x1, y1 = x0 + STRIDE, y0 + STRIDE
    for c, cam in enumerate(MOSAIC.rig.cameras):
        cx, cy, cw, ch = MOSAIC.rect[c]
        ax, ay, bx, by = max(x0, cx), max(y0, cy), min(x1, cx + cw), min(y1, cy + ch)
        if ax >= bx or ay >= by:
            continue
        a = MOSAIC.camera_from_mosaic[c]
        u = a[0, 0] * np.array([ax, bx]) + a[0, 1] * np.array([ay, by]) + a[0, 2]
        v = a[1, 0] * np.array([ax, bx]) + a[1, 1] * np.array([ay, by]) + a[1, 2]
        u0, u1 = int(max(np.floor(u.min()) - 1, 0)), int(min(np.ceil(u.max()) + 1, cam.width))
        v0, v1 = int(max(np.floor(v.min()) - 1, 0)), int(min(np.ceil(v.max()) + 1, cam.height))
        images[cam.name][v0:v1, u0:u1] = colour(cls)


def by_position(features: np.ndarray) -> np.ndarray:
    return features[np.lexsort((features[:, 2], features[:, 1]))]


# Mosaic squares (x0, y0, class): in F0's cell, in L1's (turned counter-clockwise), in B0's (upside
# down), in R0's (turned clockwise) and one across the edge x = 213 between L0's and F0's cells.
SQUARES = [(256, 64, DetClass.CAR), (64, 288, DetClass.PEDESTRIAN), (288, 512, DetClass.TRUCK),
           (544, 96, DetClass.BICYCLE), (192, 160, DetClass.BUS)]


def test_images_on_the_mosaic_give_the_known_boxes_in_their_cells(onnx_path):
    images = blank_images()
    for x0, y0, cls in SQUARES:
        paint_mosaic_square(images, x0, y0, cls)
    found = detections_from_images(images, YoloV8Detector(onnx_path), MOSAIC)
    # The square across the cell edge is centred at x = 208 < 213: kept in L0's cell, clipped at its edge.
    expected = [(cls, x0, y0, STRIDE, STRIDE) for x0, y0, cls in SQUARES[:4]] + [(DetClass.BUS, 192, 160, 21, STRIDE)]
    np.testing.assert_allclose(by_position(found.features), by_position(np.array(expected, np.float32)), atol=1e-4)
    assert np.all(found.scores > 0.95)
    cells = [MOSAIC.locate(x + 1, y + 1)[0] for _, x, y, _, _ in by_position(found.features)]
    assert sorted(cells) == sorted(["F0", "L1", "B0", "R0", "L0"])


def test_images_camera_by_camera_are_mapped_into_their_cells(onnx_path):
    # A 1920 x 1080 image is letterboxed to 640 x 360 (scale 1/3, 140 px above and below), so the
    # model's square at column 10, row 7 (320..352, 224..256) is camera pixels (960..1056, 252..348).
    images = blank_images()
    for name, cls in [("F0", DetClass.CAR), ("R1", DetClass.MOTORCYCLE)]:
        images[name][252:348, 960:1056] = colour(cls)
    found = detections_from_images(images, YoloV8Detector(onnx_path), MOSAIC, ImageDetectorConfig(on="cameras"))
    # F0's cell: x 213 + u 214 / 1920, y v 213 / 1080. R1's (row 1, column 2, turned clockwise): the
    # turned image is 1080 x 1920 with (u, v) -> (1080 - v, u), then x 427 + 213 / 1080, y 213 + 214 / 1920.
    expected = [
        (DetClass.CAR, 213 + 960 * 214 / 1920, 252 * 213 / 1080, 96 * 214 / 1920, 96 * 213 / 1080),
        (DetClass.MOTORCYCLE, 427 + (1080 - 348) * 213 / 1080, 213 + 960 * 214 / 1920, 96 * 213 / 1080, 96 * 214 / 1920),
    ]
    np.testing.assert_allclose(by_position(found.features), np.array(expected, np.float32), atol=1e-3)


def test_the_pipeline_tracks_image_frames(onnx_path):
    pipe = PerceptionPipeline(frames=3, image_detector=YoloV8Detector(onnx_path))
    images = blank_images()
    for x0, y0, cls in SQUARES[:3]:
        paint_mosaic_square(images, x0, y0, cls)
    for _ in range(2):
        rows = pipe.step(images)
    moved = blank_images()  # the car's square moves one column: IoU 0 with its track, a new track
    paint_mosaic_square(moved, 256 + STRIDE, 64, DetClass.CAR)
    for x0, y0, cls in SQUARES[1:3]:
        paint_mosaic_square(moved, x0, y0, cls)
    rows = pipe.step(moved)
    # The pedestrian and the truck: one track each over all three frames; the car: its old track over
    # frames 1-2 (confirmed at the first frame); its new one is still tentative and not yet a row.
    assert rows.features.shape == (3, 3, 5)
    seen = {int(c): rows.visible[i].tolist() for i, c in enumerate(rows.classes)}
    assert seen == {DetClass.CAR: [True, True, False], DetClass.PEDESTRIAN: [True, True, True], DetClass.TRUCK: [True, True, True]}
    car = rows.features[rows.classes == DetClass.CAR]
    np.testing.assert_allclose(car[0, 0], [DetClass.CAR, 256, 64, STRIDE, STRIDE], atol=1e-4)


def test_boxes_centred_in_the_blank_cell_or_outside_are_dropped_and_others_clipped():
    boxes = np.array([[300.0, 300.0, 20.0, 20.0],  # blank centre cell
                      [630.0, 10.0, 40.0, 10.0],  # centre beyond the right edge
                      [200.0, 50.0, 20.0, 10.0],  # centre x 210 in L0's cell: clipped at x = 213
                      [400.0, 200.0, 20.0, 20.0]])  # centre (410, 210) in F0's cell: clipped at y = 213
    placed, cam = place_in_cells(boxes, MOSAIC)
    names = ["" if c < 0 else MOSAIC.rig.cameras[c].name for c in cam]
    assert names == ["", "", "L0", "F0"]
    np.testing.assert_allclose(placed[2:], [[200, 50, 13, 10], [400, 200, 20, 13]])


def test_coco_weights_map_to_the_planners_classes_and_drop_the_rest(tmp_path):
    pytest.importorskip("onnx", reason="exporting the test's model needs onnx (the [dev] extra)")
    # A class-level grid for 80 classes: COCO's person (0) and truck (7); traffic light (9) is dropped.
    model = PatchYolo(classes=80)
    det = YoloV8Detector(export(model, tmp_path / "coco.onnx"), DetectorConfig(class_map=COCO_CLASS_MAP))
    image = np.zeros((640, 640, 3), np.uint8)
    for col, coco in [(2, 0), (6, 7), (10, 9)]:
        image[64:96, col * STRIDE : (col + 1) * STRIDE] = (0, round(255 * coco / 79), 255)
    d = det(image)
    assert sorted(d.classes.tolist()) == sorted([DetClass.PEDESTRIAN, DetClass.TRUCK])
    assert COCO_CLASS_MAP[9] == NO_CLASS and len(COCO_CLASS_MAP) == 80


def test_a_missing_or_corrupt_model_file_names_the_file(tmp_path, onnx_path):
    with pytest.raises(FileNotFoundError, match="nowhere.onnx"):
        YoloV8Detector(tmp_path / "nowhere.onnx")
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a protobuf at all")
    with pytest.raises(ValueError, match="garbage.onnx.*not a readable ONNX model"):
        YoloV8Detector(garbage)
    cut = tmp_path / "truncated.onnx"
    cut.write_bytes(onnx_path.read_bytes()[: len(onnx_path.read_bytes()) // 2])
    with pytest.raises(ValueError, match="truncated.onnx"):
        YoloV8Detector(cut)
    # A readable model with other classes than the config says: named, with the shapes.
    with pytest.raises(ValueError, match=r"patch_yolov8.onnx.*\[1, 14, 400\].*\[1, 84, N\]"):
        YoloV8Detector(onnx_path, DetectorConfig(class_map=COCO_CLASS_MAP))
    with pytest.raises(ValueError, match="image_detector"):
        PerceptionPipeline(frames=2).step(blank_images())
    with pytest.raises(ValueError, match="no camera 'B0'"):
        images = blank_images()
        del images["B0"]
        detections_from_images(images, YoloV8Detector(onnx_path), MOSAIC)


# 3D boxes (x, y, z, yaw, length, width, height, agent_type): a car 15 m ahead, a pedestrian 8 m to the
# left; agent types 1 (car) and 6 (pedestrian).
def boxes_at(t: int) -> np.ndarray:
    return np.array([[15.0 + 0.5 * t, 0.0, 0.8, 0.0, 4.5, 1.9, 1.6, 1],
                     [0.5, 8.0 - 0.1 * t, 0.9, 0.0, 0.6, 0.6, 1.75, 6]])


SURE = DetectionModelConfig(enabled=False)


def test_projected_boxes_with_a_perfect_detector_are_the_projection_tracked():
    pipe = PerceptionPipeline(frames=4, model=SURE)
    first = pipe.step(boxes_at(0))  # one frame seen: the earlier three columns are not visible
    assert first.features.shape == (2, 4, 5) and first.visible.tolist() == [[False, False, False, True]] * 2
    for t in range(1, 5):
        rows = pipe.step(boxes_at(t))
    assert rows.visible.all() and rows.features.shape == (2, 4, 5)
    assert rows.classes.tolist() == [DetClass.CAR, DetClass.PEDESTRIAN]
    assert rows.agent_rows()[2].tolist() == [1, 6]  # AgentType CAR and PEDESTRIAN, as the planner takes them
    expected, visible = project_boxes(np.stack([boxes_at(t) for t in range(1, 5)], axis=1), np.ones((2, 4), bool))
    assert visible.all()
    np.testing.assert_allclose(rows.features, expected, atol=1e-4)


def test_projected_boxes_through_the_detector_model_are_reproducible_and_reset():
    def run(pipe):
        return [pipe.step(boxes_at(t), valid=np.array([True, t < 3])).features.copy() for t in range(6)]

    pipe = PerceptionPipeline(frames=3, seed=7)
    first = run(pipe)
    pipe.reset()
    again = run(pipe)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    # The pedestrian leaves (invalid from t = 3): after three more frames no row holds it.
    last = PerceptionPipeline(frames=3, model=SURE)
    for t in range(6):
        rows = last.step(boxes_at(t), valid=np.array([True, t < 3]))
    assert rows.classes.tolist() == [DetClass.CAR]


def test_three_d_box_frames_are_what_the_closed_loop_tracker_reads():
    # The closed loop's ClosedLoopTracks and the pipeline, fed the same samples and generators, hold
    # the same rows at every step.
    log = straight_scenario(steps=60, agents=3)
    loop = ClosedLoopTracks(seed=3)
    first = build_sample(log, 20, futures=False)
    loop.rows(first)
    _, det = window_detections(first, loop.detector, 3)
    pipe = PerceptionPipeline(frames=det.visible.shape[1])
    for t in range(det.visible.shape[1]):  # the same warm-up over the first window
        seen = det.visible[:, t]
        pipe.window.push(det.features[seen, t], det.scores[seen, t])
    for step in range(21, 30):
        sample = build_sample(log, step, futures=False)
        feats, vis, _ = loop.rows(sample)
        valid = sample.agents_history_valid[:, -1] & sample.ego_history_valid[-1]
        rows = pipe.step(boxes_in_step_frames(sample)[:, -1], valid, rng=sample_rng(sample, 3))
        np.testing.assert_array_equal(rows.visible, vis)
        np.testing.assert_allclose(rows.features, feats)


def test_every_camera_of_the_default_rig_has_a_cell():
    assert sorted(c.camera for c in MOSAIC.config.cells) == sorted(CAMERA_NAMES)


def test_bad_frames_name_what_is_wrong():
    pipe = PerceptionPipeline(frames=2)
    with pytest.raises(ValueError, match=r"boxes must be \[N, 8\].*got \[3, 7\]"):
        pipe.step(np.zeros((3, 7)))
    with pytest.raises(ValueError, match=r"valid must be \[2\] bool, got \[3\]"):
        pipe.step(boxes_at(0), valid=np.ones(3, bool))
    with pytest.raises(ValueError, match="ImageDetectorConfig.on"):
        ImageDetectorConfig(on="panorama")
    assert pipe.step(np.zeros((0, 8))).features.shape == (0, 2, 5)  # nobody around: no rows


def test_image_tracks_drive_the_planner(onnx_path):
    # Camera images -> the pipeline's tracks -> Planner.plan: the network reads exactly the tracks.
    torch.manual_seed(0)
    model = PlannerNet(ModelConfig(hidden=16, context=16, heads=2, horizon=80))
    seen = []
    model.register_forward_pre_hook(lambda _m, args: seen.append(args[0]))
    planner = Planner(model, FeatureConfig(), precision="fp32")
    pipe = PerceptionPipeline(frames=planner.features.sample.history_steps + 1, image_detector=YoloV8Detector(onnx_path))
    images = blank_images()
    for x0, y0, cls in SQUARES[:3]:
        paint_mosaic_square(images, x0, y0, cls)
    for _ in range(3):
        rows = pipe.step(images)
    plan = planner.plan((straight_scenario(steps=80, agents=2), 4.0), agents=rows.agent_rows())
    assert np.isfinite(plan.trajectory).all()
    batch = seen[-1]
    k = len(rows.classes)
    assert k == 3 and batch.agents_mask[0, :k].sum() == 9 and not batch.agents_mask[0, k:].any()
    np.testing.assert_allclose(batch.agents[0, :k].numpy(), rows.features, atol=1e-4)
    assert sorted(batch.agents_type[0, :k].tolist()) == [1, 2, 6]  # car, truck, pedestrian agent types
