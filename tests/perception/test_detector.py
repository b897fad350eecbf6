"""YOLOv8 decoding through cv2.dnn on an ONNX model the test exports itself, with known boxes."""

from pathlib import Path

import numpy as np
import pytest
import torch

from boxplan.perception.classes import NUM_CLASSES, DetClass
from boxplan.perception.detector import DetectorConfig, Letterbox, YoloV8Detector, decode_yolov8, letterbox

C = NUM_CLASSES


def yolo_output() -> np.ndarray:
    """[1, 4 + C, N] with known anchors (cx, cy, w, h in 640x640 input pixels, one class score each)."""
    anchors = [
        # cx, cy, w, h, class, score
        (320, 320, 100, 50, DetClass.CAR, 0.90),  # kept
        (325, 322, 100, 50, DetClass.CAR, 0.80),  # same class, IoU 0.84 with the first: suppressed
        (322, 321, 100, 50, DetClass.PEDESTRIAN, 0.70),  # other class at the same place: kept
        (100, 500, 40, 80, DetClass.TRUCK, 0.60),  # kept
        (600, 50, 30, 30, DetClass.BUS, 0.10),  # below the confidence threshold
    ]
    n = 16  # the rest are empty anchors
    out = np.zeros((1, 4 + C, n), np.float32)
    for i, (cx, cy, w, h, cls, s) in enumerate(anchors):
        out[0, :4, i] = (cx, cy, w, h)
        out[0, 4 + cls, i] = s
        out[0, 4 + (cls + 1) % C, i] = s / 3  # a weaker runner-up class, never chosen
    return out


class ConstantYolo(torch.nn.Module):
    """Ignores its image but keeps it in the graph (adds 0 * mean), so the export traces an input."""

    def __init__(self, out: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("out", torch.from_numpy(out))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.out + 0.0 * images.mean()


@pytest.fixture(scope="module")
def onnx_path(tmp_path_factory) -> Path:
    pytest.importorskip("onnx", reason="exporting the test's model needs onnx (the [dev] extra)")
    path = tmp_path_factory.mktemp("yolo") / "tiny_yolov8.onnx"
    torch.onnx.export(
        ConstantYolo(yolo_output()), (torch.zeros(1, 3, 640, 640),), str(path),
        input_names=["images"], output_names=["output0"], opset_version=17, dynamo=False,
    )
    return path


def as_xyxy(d):
    return np.concatenate([d.boxes[:, :2], d.boxes[:, :2] + d.boxes[:, 2:]], axis=1)


def test_decoding_nms_and_classes_on_a_square_image(onnx_path):
    det = YoloV8Detector(onnx_path)
    d = det(np.zeros((640, 640, 3), np.uint8))
    assert d.classes.tolist() == [DetClass.CAR, DetClass.PEDESTRIAN, DetClass.TRUCK]
    np.testing.assert_allclose(d.scores, [0.9, 0.7, 0.6], rtol=1e-6)
    np.testing.assert_allclose(d.boxes, [[270, 295, 100, 50], [272, 296, 100, 50], [80, 460, 40, 80]], atol=1e-4)


def test_letterbox_is_undone_on_a_wide_image(onnx_path):
    # 1280 x 640 -> scale 0.5, resized to 640 x 320, padded 160 above and below.
    det = YoloV8Detector(onnx_path)
    out, lb = det.raw(np.zeros((640, 1280, 3), np.uint8))
    assert out.shape == (1, 4 + C, 16)
    assert (lb.scale, lb.pad_x, lb.pad_y) == (0.5, 0, 160)
    d = det(np.zeros((640, 1280, 3), np.uint8))
    car = d.boxes[d.classes == DetClass.CAR][0]
    np.testing.assert_allclose(car, [540, 270, 200, 100], atol=1e-3)  # centre (640, 320), 200 x 100
    truck = d.boxes[d.classes == DetClass.TRUCK][0]
    # (100, 500) in input pixels -> ((100 - 0) / 0.5, (500 - 160) / 0.5) = (200, 680): the box runs off
    # the bottom (y 600..760 in a 640-high image) and is clipped there.
    np.testing.assert_allclose(truck, [160, 600, 80, 40], atol=1e-3)


def test_thresholds_and_class_map_are_configurable():
    out = yolo_output()
    lb = Letterbox(scale=1.0, pad_x=0, pad_y=0, image_size=(640, 640))
    d = decode_yolov8(out, lb, DetectorConfig(conf_threshold=0.05))
    assert DetClass.BUS in d.classes.tolist() and len(d) == 4
    d = decode_yolov8(out, lb, DetectorConfig(nms_iou=0.95))  # the two cars' IoU (0.84) now passes
    assert d.classes.tolist().count(DetClass.CAR) == 2
    flipped = tuple(reversed(range(C)))  # a model trained with the reverse class order
    d = decode_yolov8(out, lb, DetectorConfig(class_map=flipped))
    assert d.classes.tolist() == [C - 1 - DetClass.CAR, C - 1 - DetClass.PEDESTRIAN, C - 1 - DetClass.TRUCK]


def test_letterbox_numbers():
    img = np.full((100, 300, 3), 200, np.uint8)
    boxed, lb = letterbox(img, (640, 640))
    assert boxed.shape == (640, 640, 3)
    assert lb.scale == pytest.approx(640 / 300) and lb.pad_x == 0 and lb.pad_y == (640 - 213) // 2
    assert np.all(boxed[0] == 114) and np.all(boxed[320] == 200)


def test_errors_name_what_is_wrong(tmp_path):
    with pytest.raises(FileNotFoundError, match="downloads nothing"):
        YoloV8Detector(tmp_path / "missing.onnx")
    lb = Letterbox(1.0, 0, 0, (640, 640))
    with pytest.raises(ValueError, match=r"\[1, 14, N\]"):
        decode_yolov8(np.zeros((1, 12, 5)), lb)
    assert len(decode_yolov8(np.zeros((1, 14, 5)), lb)) == 0
