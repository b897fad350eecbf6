"""boxplan.perception: the paper's vision-centric input, arrays in and arrays out.

An 8-camera surround rig (`rig`), the 3x3 mosaic with a blank centre (`mosaic`), 3D ego-frame boxes ->
2D mosaic boxes (class, x_tl, y_tl, w, h) (`projection`), a ByteTrack-style tracker (`tracker`), a
YOLOv8 ONNX detector through cv2.dnn (`detector`), a detector model over projected boxes
(`detection_model`), the one pipeline detector -> tracker -> mosaic boxes over either 3D boxes or the
eight camera images (`pipeline`), ablation noise (`noise`) and drawing helpers (`draw`). Depends on nothing else in boxplan (it knows no Scenario).
"""

from boxplan.perception.classes import (
    AGENT_TYPE_TO_CLASS,
    CLASS_NAMES,
    NO_CLASS,
    NUM_CLASSES,
    DetClass,
    agent_type_to_class,
)
from boxplan.perception.detector import (
    COCO_CLASS_MAP,
    Detections,
    DetectorConfig,
    Letterbox,
    YoloV8Detector,
    decode_yolov8,
    letterbox,
)
from boxplan.perception.draw import draw_boxes, draw_grid
from boxplan.perception.mosaic import (
    Cell,
    Mosaic,
    MosaicConfig,
    Rotation,
    build_mosaic,
    camera_pixel_to_mosaic,
    default_mosaic,
    mosaic_to_camera,
)
from boxplan.perception.noise import (
    NoiseConfig,
    NoisyBoxes,
    apply_noise,
    drop_detections,
    jitter_boxes,
    switch_ids,
)
from boxplan.perception.pipeline import (
    FrameDetections,
    ImageDetectorConfig,
    PerceptionPipeline,
    TrackedRows,
    detections_from_boxes,
    detections_from_images,
    place_in_cells,
)
from boxplan.perception.projection import Projection, ProjectionConfig, project_boxes, project_boxes_detailed
from boxplan.perception.rig import CAMERA_NAMES, Camera, Rig
from boxplan.perception.tracker import ByteTracker, TrackerConfig, TrackUpdate, track_sequence, tracks_to_rows

__all__ = [
    "AGENT_TYPE_TO_CLASS",
    "COCO_CLASS_MAP",
    "CAMERA_NAMES",
    "CLASS_NAMES",
    "NO_CLASS",
    "NUM_CLASSES",
    "ByteTracker",
    "Camera",
    "Cell",
    "DetClass",
    "Detections",
    "DetectorConfig",
    "FrameDetections",
    "ImageDetectorConfig",
    "Letterbox",
    "Mosaic",
    "MosaicConfig",
    "NoiseConfig",
    "NoisyBoxes",
    "PerceptionPipeline",
    "Projection",
    "ProjectionConfig",
    "Rig",
    "Rotation",
    "TrackUpdate",
    "TrackedRows",
    "TrackerConfig",
    "YoloV8Detector",
    "agent_type_to_class",
    "apply_noise",
    "build_mosaic",
    "camera_pixel_to_mosaic",
    "decode_yolov8",
    "detections_from_boxes",
    "detections_from_images",
    "default_mosaic",
    "draw_boxes",
    "draw_grid",
    "drop_detections",
    "jitter_boxes",
    "letterbox",
    "mosaic_to_camera",
    "place_in_cells",
    "project_boxes",
    "project_boxes_detailed",
    "switch_ids",
    "track_sequence",
    "tracks_to_rows",
]
