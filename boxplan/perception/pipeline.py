"""One perception pipeline: detector -> tracker -> mosaic boxes, frame by frame.

A frame is either the ego-frame 3D boxes of the objects around the ego (logs without images: they are
projected into the mosaic and the detector model draws what a camera detector would report), or the
eight camera images (a YOLOv8 ONNX model through OpenCV DNN, the user's weights). Both give the same
thing, one frame's detections as mosaic boxes (class, x_tl, y_tl, w, h) with scores, each inside the
mosaic cell of the camera it was seen in, and a `TrackWindow` (one ByteTracker, its state carried from
frame to frame) groups them into one row per track over the last `frames` frames.

Images are detected in one of two ways (`ImageDetectorConfig.on`):
- "mosaic" (the paper's): the eight images are stitched into the 640 x 640 mosaic and the detector runs
  once on it; a box is kept in the cell that holds its centre and clipped to that cell (a projected box
  never crosses a cell edge either); a box centred in the blank centre cell or outside the mosaic is
  dropped.
- "cameras": the detector runs on each camera's own image, upright and at full resolution, and each
  box is mapped into that camera's cell as a projected box is (`Mosaic.camera_rect_to_mosaic`).
Either way boxes smaller than `min_size_px` in the mosaic are dropped, as the projection drops them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from boxplan.checks import choice_field, float_field
from boxplan.perception.classes import CLASS_TO_AGENT_TYPE
from boxplan.perception.detection_model import DetectionModelConfig, detect, rows_of_tracks
from boxplan.perception.detector import Detections, YoloV8Detector
from boxplan.perception.mosaic import Mosaic, default_mosaic
from boxplan.perception.projection import ProjectionConfig, project_boxes_detailed
from boxplan.perception.tracker import TrackerConfig, TrackUpdate, TrackWindow

DETECT_ON = ("mosaic", "cameras")


@dataclass(frozen=True)
class FrameDetections:
    """One frame's detections in the mosaic: features [D, 5] float32 (class, x_tl, y_tl, w, h), scores
    [D] float64 in [0, 1]."""

    features: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.scores.shape[0])


@dataclass(frozen=True)
class TrackedRows:
    """The tracks of the last F frames (F = the pipeline's `frames`): features [K, F, 5] float64 (class, x_tl, y_tl, w, h) in mosaic
    pixels, zero where the track was not matched; visible [K, F] bool; classes [K] int64 DetClass of
    each track's most recent detection. Rows are tracks, ascending by id; column F - 1 is the newest
    frame."""

    features: np.ndarray
    visible: np.ndarray
    classes: np.ndarray

    def agent_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(features [K, F, 5], visible [K, F], agent type [K] int64): the rows as `Planner.plan(...,
        agents=...)` takes them, each track's detector class mapped to its agent type."""
        types = CLASS_TO_AGENT_TYPE[self.classes] if self.classes.size else np.zeros(0, dtype=np.int64)
        return self.features, self.visible, types


@dataclass(frozen=True)
class ImageDetectorConfig:
    """on: "mosaic" (detect once on the stitched mosaic, the paper's) or "cameras" (each image apart).
    min_size_px: boxes narrower or shorter than this in the mosaic are dropped."""

    on: str = "mosaic"
    min_size_px: float = ProjectionConfig().min_size_px

    def __post_init__(self) -> None:
        choice_field(self, "on", DETECT_ON)
        float_field(self, "min_size_px", low=0.0)


def place_in_cells(boxes: np.ndarray, mosaic: Mosaic) -> tuple[np.ndarray, np.ndarray]:
    """Put mosaic boxes into the cells holding their centres.

    boxes: [D, 4] float (x_tl, y_tl, w, h) in mosaic pixels. Returns (boxes [D, 4] float64 clipped to
    their cells, camera [D] int64 rig index of each cell, -1 where the centre lies in a blank cell or
    outside the mosaic; those boxes are left as they were).
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    cam, _, _ = mosaic.mosaic_to_camera(boxes[:, 0] + 0.5 * boxes[:, 2], boxes[:, 1] + 0.5 * boxes[:, 3])
    rect = mosaic.rect[np.maximum(cam, 0)]  # [D, 4] (x0, y0, w, h) of each cell
    x0 = np.maximum(boxes[:, 0], rect[:, 0])
    y0 = np.maximum(boxes[:, 1], rect[:, 1])
    x1 = np.minimum(boxes[:, 0] + boxes[:, 2], rect[:, 0] + rect[:, 2])
    y1 = np.minimum(boxes[:, 1] + boxes[:, 3], rect[:, 1] + rect[:, 3])
    clipped = np.stack([x0, y0, x1 - x0, y1 - y0], axis=1)
    return np.where((cam >= 0)[:, None], clipped, boxes), cam


def detections_from_boxes(
    boxes: np.ndarray,
    valid: np.ndarray | None,
    rng: np.random.Generator,
    model: DetectionModelConfig = DetectionModelConfig(),
    mosaic: Mosaic | None = None,
    projection: ProjectionConfig | None = None,
) -> FrameDetections:
    """One frame of N objects' 3D boxes -> what the detector model reports (see `detection_model`).

    boxes: [N, 8] (x, y, z, yaw, length, width, height, agent_type) in the ego frame; valid: [N] bool or
    None (all). With `model.enabled` False: the perfect projected boxes, scored 1.
    """
    mosaic = mosaic or default_mosaic()
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, 8)
    if boxes.ndim != 2 or boxes.shape[1] != 8:
        raise ValueError(f"detections_from_boxes: boxes must be [N, 8] (x, y, z, yaw, length, width, height, agent_type), got {list(boxes.shape)}")
    valid = np.ones(len(boxes), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if valid.shape != (len(boxes),):
        raise ValueError(f"detections_from_boxes: valid must be [{len(boxes)}] bool, got {list(valid.shape)}")
    proj = project_boxes_detailed(boxes[:, None], valid[:, None], mosaic, projection)
    if not model.enabled:
        seen = proj.visible[:, 0]
        return FrameDetections(proj.features[seen, 0], np.ones(int(seen.sum())))
    det = detect(proj, rng, model, mosaic)
    seen = det.visible[:, 0]
    return FrameDetections(det.features[seen, 0], det.scores[seen, 0].astype(np.float64))


def detections_from_images(
    images: Mapping[str, np.ndarray],
    detector: YoloV8Detector,
    mosaic: Mosaic | None = None,
    config: ImageDetectorConfig = ImageDetectorConfig(),
) -> FrameDetections:
    """The eight camera images -> the detector's boxes in the mosaic cells.

    images: camera name -> [H, W, 3] uint8 BGR image of that camera's size (`Mosaic.build`'s input;
    a missing camera raises). The detector's classes are mapped to DetClass by its config's class_map.
    """
    mosaic = mosaic or default_mosaic()
    if config.on == "mosaic":
        found = detector(mosaic.build(dict(images)))
        boxes, cam = place_in_cells(found.boxes, mosaic)
        return _kept(boxes, cam >= 0, found, config.min_size_px)
    parts = []
    for cell in mosaic.config.cells:
        image = images.get(cell.camera)
        if image is None:
            raise ValueError(f"detections_from_images: images has no camera {cell.camera!r} (got {sorted(images)})")
        c = mosaic.rig.index(cell.camera)
        found = detector(_camera_image(image, mosaic, c))
        corners = np.concatenate([found.boxes[:, :2], found.boxes[:, :2] + found.boxes[:, 2:]], axis=1)
        xyxy = mosaic.camera_rect_to_mosaic(np.full(len(found), c), corners)
        boxes = np.concatenate([xyxy[:, :2], xyxy[:, 2:] - xyxy[:, :2]], axis=1)
        parts.append(_kept(boxes, np.ones(len(found), dtype=bool), found, config.min_size_px))
    return FrameDetections(
        np.concatenate([p.features for p in parts]) if parts else np.zeros((0, 5), np.float32),
        np.concatenate([p.scores for p in parts]) if parts else np.zeros(0),
    )


def _camera_image(image: np.ndarray, mosaic: Mosaic, c: int) -> np.ndarray:
    cam = mosaic.rig.cameras[c]
    image = np.asarray(image)
    if image.shape != (cam.height, cam.width, 3) or image.dtype != np.uint8:
        raise ValueError(
            f"detections_from_images: images[{cam.name!r}] must be [{cam.height}, {cam.width}, 3] uint8, "
            f"got {list(image.shape)} {image.dtype}"
        )
    return image


def _kept(boxes: np.ndarray, keep: np.ndarray, found: Detections, min_size_px: float) -> FrameDetections:
    keep = keep & (boxes[:, 2] >= min_size_px) & (boxes[:, 3] >= min_size_px)
    features = np.concatenate([found.classes[keep, None].astype(np.float64), boxes[keep]], axis=1)
    return FrameDetections(features.astype(np.float32), found.scores[keep].astype(np.float64))


@dataclass
class PerceptionPipeline:
    """detector -> tracker -> mosaic boxes, one frame per `step`, the tracker's state carried across
    steps (a closed loop keeps one pipeline per run).

    frames: how many frames of each track `rows` returns (the network's history length).
    image_detector: the YOLOv8 model for image frames (None: only 3D-box frames can be stepped).
    seed: the generator of the detector model's draws on 3D-box frames (a `step` may pass its own).
    """

    frames: int
    model: DetectionModelConfig = field(default_factory=DetectionModelConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    image_detector: YoloV8Detector | None = None
    image_config: ImageDetectorConfig = field(default_factory=ImageDetectorConfig)
    mosaic: Mosaic = field(default_factory=default_mosaic)
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        self.window = TrackWindow(self.frames, self.tracker)
        self.rng = np.random.default_rng(self.seed)

    def reset(self) -> None:
        """Forget every track (a new run); the generator is seeded again."""
        self.__post_init__()

    def detect(
        self, frame: np.ndarray | Mapping[str, np.ndarray], valid: np.ndarray | None = None, rng: np.random.Generator | None = None
    ) -> FrameDetections:
        """One frame's detections: `frame` is [N, 8] ego-frame 3D boxes (with `valid` [N]) or a mapping
        camera name -> image."""
        if isinstance(frame, Mapping):
            if self.image_detector is None:
                raise ValueError("PerceptionPipeline: image frames need an image_detector (a YoloV8Detector on your ONNX weights)")
            return detections_from_images(frame, self.image_detector, self.mosaic, self.image_config)
        return detections_from_boxes(frame, valid, rng or self.rng, self.model, self.mosaic, self.projection)

    def push(self, detections: FrameDetections) -> TrackUpdate:
        """Track one frame's detections (made here or elsewhere)."""
        return self.window.push(detections.features, detections.scores)

    def step(
        self, frame: np.ndarray | Mapping[str, np.ndarray], valid: np.ndarray | None = None, rng: np.random.Generator | None = None
    ) -> TrackedRows:
        """Detect and track one frame, then return the window's tracks (`rows`)."""
        self.push(self.detect(frame, valid, rng))
        return self.rows()

    def rows(self) -> TrackedRows:
        """The tracks over the last `frames` frames; before that many frames were stepped, the
        columns of the frames not yet seen are not visible (the newest frame is always the last)."""
        feats, vis, cls = rows_of_tracks(*self.window.rows())
        missing = self.frames - vis.shape[1]
        if missing:
            feats = np.concatenate([np.zeros((len(feats), missing, 5), feats.dtype), feats], axis=1)
            vis = np.concatenate([np.zeros((len(vis), missing), bool), vis], axis=1)
        return TrackedRows(np.where(vis[..., None], feats, 0.0).astype(np.float64), vis, cls)
