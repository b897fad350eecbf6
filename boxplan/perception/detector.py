"""YOLOv8 from an ONNX file through OpenCV's DNN module: letterbox, decode, class-wise NMS.

The weights are the user's file (e.g. a YOLOv8 trained on nuImages' 10 classes and exported with
`yolo export format=onnx`); nothing is downloaded. YOLOv8's detection head gives one output
[1, 4 + C, N]: for each of N anchors, the box centre, width and height (cx, cy, w, h) in the network's
input pixels followed by C class scores (already sigmoid-activated, no objectness). Decoding takes each
anchor's best class, keeps scores >= conf_threshold, undoes the letterbox and runs NMS per class
(cv2.dnn.NMSBoxesBatched).

Images are OpenCV's BGR uint8; the network is fed RGB in [0, 1], NCHW, as ultralytics trains it.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from boxplan.checks import bool_field, float_field, int_field
from boxplan.perception.classes import NO_CLASS, NUM_CLASSES, DetClass
from boxplan.perception.opencv import opencv

COCO_CLASS_MAP: tuple[int, ...] = tuple(
    {0: DetClass.PEDESTRIAN, 1: DetClass.BICYCLE, 2: DetClass.CAR, 3: DetClass.MOTORCYCLE, 5: DetClass.BUS, 7: DetClass.TRUCK}.get(i, NO_CLASS)
    for i in range(80)
)
"""`DetectorConfig.class_map` for a YOLOv8 trained on COCO's 80 classes (ultralytics' stock weights):
person, bicycle, car, motorcycle, bus and truck become the matching DetClass, the other 74 classes are
dropped (NO_CLASS)."""


@dataclass(frozen=True)
class DetectorConfig:
    """input_size: network input (width, height). class_map: model output class index -> DetClass id,
    or NO_CLASS (-1) for a class the planner does not use (its detections are dropped); its length is
    the model's class count. Default: the model was trained on the 10 DetClass classes in their order;
    `COCO_CLASS_MAP` for COCO-trained weights."""

    input_size: tuple[int, int] = (640, 640)
    conf_threshold: float = 0.25
    nms_iou: float = 0.45
    max_detections: int = 300
    pad_value: int = 114
    swap_rb: bool = True
    class_map: tuple[int, ...] = tuple(range(NUM_CLASSES))

    def __post_init__(self) -> None:
        float_field(self, "conf_threshold", low=0.0, high=1.0)
        float_field(self, "nms_iou", above=0.0, high=1.0)
        int_field(self, "max_detections", low=1)
        int_field(self, "pad_value", low=0)
        bool_field(self, "swap_rb")
        size = self.input_size
        if not (isinstance(size, tuple) and len(size) == 2 and all(isinstance(v, numbers.Integral) and v >= 1 for v in size)):
            raise ValueError(f"DetectorConfig.input_size must be (width, height) in pixels, got {size!r}")
        if not all(isinstance(c, numbers.Integral) and not isinstance(c, bool) for c in self.class_map):
            raise ValueError(f"DetectorConfig.class_map must hold integer DetClass ids, got {self.class_map!r}")
        if not 0.0 <= self.conf_threshold <= 1.0 or not 0.0 < self.nms_iou <= 1.0:
            raise ValueError(f"DetectorConfig: conf_threshold in [0, 1] and nms_iou in (0, 1] expected, got {self.conf_threshold}, {self.nms_iou}")
        if not self.class_map or any(c < NO_CLASS or c >= NUM_CLASSES for c in self.class_map):
            raise ValueError(
                f"DetectorConfig.class_map entries must be DetClass ids in [0, {NUM_CLASSES}) or NO_CLASS (-1), got {self.class_map}"
            )


@dataclass(frozen=True)
class Letterbox:
    """How an image was fitted into the network input: input = image * scale + (pad_x, pad_y)."""

    scale: float
    pad_x: int
    pad_y: int
    image_size: tuple[int, int]
    """(width, height) of the original image."""


@dataclass(frozen=True)
class Detections:
    """boxes [D, 4] float32 (x_tl, y_tl, w, h) in image pixels; scores [D] float32; classes [D] int64
    DetClass ids; sorted by score, highest first."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray

    def __len__(self) -> int:
        return int(self.scores.shape[0])


def letterbox(image: np.ndarray, size: tuple[int, int], pad_value: int = 114) -> tuple[np.ndarray, Letterbox]:
    """Resize `image` [H, W, 3] keeping its aspect ratio and pad it, centred, to size (width, height)."""
    cv2 = opencv()
    h, w = image.shape[:2]
    sw, sh = size
    scale = min(sw / w, sh / h)
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    pad_x, pad_y = (sw - nw) // 2, (sh - nh) // 2
    out = np.full((sh, sw, 3), pad_value, dtype=np.uint8)
    resized = image if (nw, nh) == (w, h) else cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR)
    out[pad_y : pad_y + nh, pad_x : pad_x + nw] = resized
    return out, Letterbox(scale=scale, pad_x=pad_x, pad_y=pad_y, image_size=(w, h))


def decode_yolov8(output: np.ndarray, lb: Letterbox, config: DetectorConfig | None = None) -> Detections:
    """Decode YOLOv8's raw output into image-space detections.

    output: [1, 4 + C, N] or [4 + C, N] float (cx, cy, w, h in input pixels, then C class scores).
    lb: the letterbox the input was made with. C must equal len(config.class_map).
    """
    config = config or DetectorConfig()
    out = np.asarray(output, dtype=np.float32)
    if out.ndim == 3 and out.shape[0] == 1:
        out = out[0]
    n_cls = len(config.class_map)
    if out.ndim != 2 or out.shape[0] != 4 + n_cls:
        raise ValueError(f"decode_yolov8: output must be [1, {4 + n_cls}, N] (4 box numbers + {n_cls} classes), got {list(np.shape(output))}")
    pred = out.T  # [N, 4 + C]
    cls_idx = pred[:, 4:].argmax(axis=1)
    score = pred[np.arange(pred.shape[0]), 4 + cls_idx]
    class_map = np.asarray(config.class_map, dtype=np.int64)
    # An anchor whose best class is one the planner does not use is dropped, not relabelled.
    keep = (score >= config.conf_threshold) & (class_map[cls_idx] != NO_CLASS)
    pred, cls_idx, score = pred[keep], cls_idx[keep], score[keep]
    # Centre boxes in input pixels -> top-left boxes in image pixels, clipped to the image.
    w_img, h_img = lb.image_size
    x0 = np.clip((pred[:, 0] - 0.5 * pred[:, 2] - lb.pad_x) / lb.scale, 0, w_img)
    y0 = np.clip((pred[:, 1] - 0.5 * pred[:, 3] - lb.pad_y) / lb.scale, 0, h_img)
    x1 = np.clip((pred[:, 0] + 0.5 * pred[:, 2] - lb.pad_x) / lb.scale, 0, w_img)
    y1 = np.clip((pred[:, 1] + 0.5 * pred[:, 3] - lb.pad_y) / lb.scale, 0, h_img)
    boxes = np.stack([x0, y0, x1 - x0, y1 - y0], axis=1).astype(np.float32)
    classes = class_map[cls_idx]
    if score.size:
        idx = np.asarray(
            opencv().dnn.NMSBoxesBatched(
                boxes.tolist(), score.tolist(), classes.astype(np.int32).tolist(), config.conf_threshold, config.nms_iou
            ),
            dtype=np.int64,
        ).reshape(-1)
    else:
        idx = np.zeros(0, dtype=np.int64)
    idx = idx[np.argsort(-score[idx], kind="stable")][: config.max_detections]
    return Detections(boxes=boxes[idx], scores=score[idx].astype(np.float32), classes=classes[idx])


class YoloV8Detector:
    """A YOLOv8 ONNX model run by cv2.dnn. `detector(image_bgr)` -> Detections in image pixels.

    A file that is missing, unreadable as ONNX, or whose network fails on an input of
    `config.input_size` or gives another output than [1, 4 + len(class_map), N] raises at once,
    naming the file (one forward pass on a blank input checks it)."""

    def __init__(self, onnx_path: str | Path, config: DetectorConfig | None = None) -> None:
        path = Path(onnx_path)
        if not path.is_file():
            raise FileNotFoundError(
                f"YOLOv8 ONNX weights not found at {path}: pass your own exported model "
                "(e.g. `yolo export model=best.pt format=onnx`); boxplan downloads nothing"
            )
        self.path = path
        self.config = config or DetectorConfig()
        cv2 = opencv()
        try:
            self.net = cv2.dnn.readNetFromONNX(str(path))
        except cv2.error as e:
            raise ValueError(f"{path}: not a readable ONNX model for OpenCV's DNN module ({_opencv_reason(e)})") from None
        if self.net.empty():
            raise ValueError(f"{path}: OpenCV's DNN module read no network from this file")
        self._check_output()

    def _check_output(self) -> None:
        w, h = self.config.input_size
        out, _ = self.raw(np.full((h, w, 3), self.config.pad_value, dtype=np.uint8))
        n_cls = len(self.config.class_map)
        if out.ndim != 3 or out.shape[0] != 1 or out.shape[1] != 4 + n_cls:
            raise ValueError(
                f"{self.path}: the model's output is {list(out.shape)}, expected YOLOv8's [1, {4 + n_cls}, N] "
                f"(cx, cy, w, h and {n_cls} class scores; set DetectorConfig.class_map to the model's classes)"
            )

    def preprocess(self, image: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        """[H, W, 3] uint8 BGR -> ([1, 3, h_in, w_in] float32 blob, letterbox)."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"YoloV8Detector: image must be [H, W, 3] uint8 (BGR), got {list(image.shape)} {image.dtype}")
        boxed, lb = letterbox(image, self.config.input_size, self.config.pad_value)
        blob = opencv().dnn.blobFromImage(boxed, scalefactor=1.0 / 255.0, swapRB=self.config.swap_rb)
        return blob, lb

    def raw(self, image: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        """The network's raw output [1, 4 + C, N] for `image`, and the letterbox used."""
        blob, lb = self.preprocess(image)
        cv2 = opencv()
        try:
            self.net.setInput(blob)
            return np.asarray(self.net.forward()), lb
        except cv2.error as e:
            raise ValueError(
                f"{self.path}: the network failed on a {list(blob.shape)} input ({_opencv_reason(e)}); "
                "is DetectorConfig.input_size the size it was exported with?"
            ) from None

    def __call__(self, image: np.ndarray) -> Detections:
        out, lb = self.raw(image)
        return decode_yolov8(out, lb, self.config)


def _opencv_reason(err: Exception) -> str:
    """OpenCV's error text is a multi-line traceback of its C++ side; its last non-empty line says why."""
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    return lines[-1] if lines else type(err).__name__
