"""The paper's agent input: each agent's 3D box, seen from the ego's own pose at every history step
through the 8-camera rig, as a 2D mosaic box (class, x_tl, y_tl, w, h). By default the boxes then go
through the detector model and ByteTrack (`tracked_box_features`): rows are tracks, not objects, and
the objects' own identities never reach the features. Scene calls perception, never the other way round."""

from __future__ import annotations

import zlib
from dataclasses import dataclass, fields

import numpy as np

from boxplan.perception.classes import CLASS_TO_AGENT_TYPE
from boxplan.perception.detection_model import (
    DISTANCE_BINS,
    DetectedBoxes,
    DetectionModelConfig,
    detect,
    identity_switches,
    miss_counts,
    track_classes,
    track_detections,
    tracked_rows,
)
from boxplan.perception.noise import NoiseConfig, apply_noise
from boxplan.perception.projection import Projection, project_boxes, project_boxes_detailed
from boxplan.perception.tracker import TrackerConfig, TrackWindow
from boxplan.scene.frames import wrap_angle
from boxplan.scene.samples import PlanningSample
from boxplan.scene.scenario import AgentType

# Box heights by type (logs in 2D carry none): typical nuScenes annotation heights, metres.
DEFAULT_HEIGHT = {
    AgentType.UNKNOWN: 1.5,
    AgentType.CAR: 1.6,
    AgentType.TRUCK: 3.0,
    AgentType.BUS: 3.3,
    AgentType.TRAILER: 3.5,
    AgentType.CONSTRUCTION_VEHICLE: 3.0,
    AgentType.PEDESTRIAN: 1.75,
    AgentType.BICYCLE: 1.3,
    AgentType.MOTORCYCLE: 1.5,
    AgentType.TRAFFIC_CONE: 0.8,
    AgentType.BARRIER: 1.0,
    AgentType.STATIC_OBJECT: 1.0,
}
_HEIGHTS = np.array([DEFAULT_HEIGHT[t] for t in AgentType])


def boxes_in_step_frames(sample: PlanningSample) -> np.ndarray:
    """[N, H, 8] agent boxes (x, y, z, yaw, length, width, height, type), each step in the ego frame of
    that same step (the cameras ride on the ego)."""
    ego = sample.ego_history  # [H, 5] in the t0 frame
    agents = sample.agents_history  # [N, H, 5]
    n, h = agents.shape[:2]
    c, s = np.cos(ego[:, 2]), np.sin(ego[:, 2])
    dx = agents[..., 0] - ego[None, :, 0]
    dy = agents[..., 1] - ego[None, :, 1]
    height = _HEIGHTS[sample.agents_type]
    out = np.empty((n, h, 8))
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    out[..., 2] = (height / 2)[:, None]
    out[..., 3] = wrap_angle(agents[..., 2] - ego[None, :, 2])
    out[..., 4:6] = sample.agents_size[:, None, :]
    out[..., 6] = height[:, None]
    out[..., 7] = sample.agents_type[:, None]
    return out


def image_box_features(
    sample: PlanningSample, noise: NoiseConfig = NoiseConfig(), seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """[N, H, 5] float (class, x_tl, y_tl, w, h) in mosaic pixels and [N, H] bool: seen by a camera.

    A step counts only where both the agent and the ego are valid (the ego's pose places the cameras).
    With `noise`, boxes look like a detector's and tracker's: jittered corners, missed detections, and
    identity switches; after a switch the object's current track starts there, so the steps before the
    latest switch leave its row (the lost track is not an object tracked at t0). The noise is drawn
    from a generator seeded by (seed, scenario id, t0), so a cache is reproducible."""
    valid = sample.agents_history_valid & sample.ego_history_valid[None, :]
    if valid.size == 0:
        return np.zeros(valid.shape + (5,)), valid
    features, visible = project_boxes(boxes_in_step_frames(sample), valid)
    visible = visible & valid
    if noise != NoiseConfig():
        rng = sample_rng(sample, seed)
        noisy = apply_noise(features, visible, noise, rng)
        current = noisy.track_ids == noisy.track_ids[np.arange(len(visible)), _last_visible(noisy.visible)][:, None]
        features, visible = noisy.features, noisy.visible & current
    return np.where(visible[..., None], features, 0.0).astype(np.float64), visible


@dataclass(frozen=True)
class TrackedBoxes:
    """A sample's tracked mosaic boxes and what perception got wrong in it.

    features [K, H, 5] float64 (class, x_tl, y_tl, w, h), zero where the track was not matched;
    visible [K, H] bool; agent_type [K] int64 AgentType of each track's detected class.
    id_switches: identity switches of the objects' main views; shown, missed: [len(DISTANCE_BINS) - 1]
    int64 objects in view and those the detector model missed, by camera distance (`miss_counts`).
    """

    features: np.ndarray
    visible: np.ndarray
    agent_type: np.ndarray
    id_switches: int
    shown: np.ndarray
    missed: np.ndarray


def sample_rng(sample: PlanningSample, seed: int) -> np.random.Generator:
    """The generator of a sample's perception draws: seeded by (seed, scenario id, t0), so a cache is
    reproducible sample by sample."""
    return np.random.default_rng([seed, zlib.crc32(sample.scenario_id.encode()), sample.t0_index])


def tracked_box_features(
    sample: PlanningSample,
    detector: DetectionModelConfig = DetectionModelConfig(),
    tracker: TrackerConfig = TrackerConfig(),
    seed: int = 0,
    max_tracks: int | None = None,
) -> TrackedBoxes:
    """Project every agent over the history, draw the detector model's output and track it (from a
    fresh tracker at the window's first step). With `max_tracks`, only that many tracks are kept: the
    most recently matched first, and among those the largest boxes (the nearest objects)."""
    proj, det = window_detections(sample, detector, seed)
    ids = track_detections(det, tracker)
    feats, vis, cls = keep_tracks(*tracked_rows(det, ids), max_tracks)
    shown, missed = miss_counts(proj.distance, det.shown, det.detected, DISTANCE_BINS)
    return TrackedBoxes(
        features=np.where(vis[..., None], feats, 0.0).astype(np.float64),
        visible=vis,
        agent_type=_agent_types(cls),
        id_switches=identity_switches(ids, len(proj.visible)),
        shown=shown,
        missed=missed,
    )


def window_detections(
    sample: PlanningSample, detector: DetectionModelConfig, seed: int, last_only: bool = False
) -> tuple[Projection, DetectedBoxes]:
    """Every agent projected over the sample's history ([N, H] arrays) and the detector model's draw
    from `sample_rng`; `last_only`: t0's frame alone ([N, 1])."""
    valid = sample.agents_history_valid & sample.ego_history_valid[None, :]
    n, h = valid.shape
    if n == 0:
        valid = np.zeros((0, h), dtype=bool)
    boxes = boxes_in_step_frames(sample)
    if last_only:
        boxes, valid = boxes[:, -1:], valid[:, -1:]
    proj = project_boxes_detailed(boxes, valid)
    return proj, detect(proj, sample_rng(sample, seed), detector)


def keep_tracks(
    feats: np.ndarray, vis: np.ndarray, cls: np.ndarray, max_tracks: int | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At most `max_tracks` of the tracks (features [K, H, 5], visible [K, H], class [K]): the most
    recently matched first, and among those the largest boxes (the nearest objects); order kept."""
    if max_tracks is None or len(feats) <= max_tracks:
        return feats, vis, cls
    last = _last_visible(vis)
    area = feats[np.arange(len(feats)), last, 3] * feats[np.arange(len(feats)), last, 4]
    keep = np.sort(np.lexsort((-area, -last))[:max_tracks])
    return feats[keep], vis[keep], cls[keep]


def _agent_types(cls: np.ndarray) -> np.ndarray:
    return CLASS_TO_AGENT_TYPE[cls] if cls.size else np.zeros(0, dtype=np.int64)


class ClosedLoopTracks:
    """The agent rows of one closed-loop run: one `TrackWindow` (one ByteTracker) for the whole run,
    fed only each new step's detections.

    A step's detections are the detector model applied to that step's projected boxes, drawn from
    `sample_rng` of the sample at that step (seeded by seed, scenario and step). The rows are each
    track's boxes over the last H frames, grouped as the cache's `rows_of_tracks` groups them
    (`TrackWindow.track_rows`) and kept by its `keep_tracks`.

    The first step of a run warms the tracker up over that sample's history window exactly as the cache
    builds a sample (the same detections, a fresh tracker at the window's first frame), so the first
    plan reads what a cached sample at the same t0 holds. Later steps can differ from a cached sample
    at their t0, whose window starts from a fresh tracker: the closed loop remembers tracks born before
    the window (a track lost before it may be found again under its old id), and a fresh tracker
    confirms every confident box of its first frame at once where the closed loop needs a second match.
    With every object detected throughout, both hold the same boxes in the same rows.
    A sample of another scenario, or one not at the step after the last, starts a new run.
    """

    def __init__(
        self,
        detector: DetectionModelConfig = DetectionModelConfig(),
        tracker: TrackerConfig = TrackerConfig(),
        seed: int = 0,
        max_tracks: int | None = None,
    ) -> None:
        self.detector, self.tracker, self.seed, self.max_tracks = detector, tracker, seed, max_tracks
        self.window: TrackWindow | None = None
        self._run: tuple[str, int] | None = None  # (scenario id, t0 index of the last step)

    def continues(self, sample: PlanningSample) -> bool:
        """Whether `sample` is the next step of this run (else `rows` starts a new run)."""
        return self.window is not None and self._run == (sample.scenario_id, sample.t0_index - 1)

    def rows(
        self, sample: PlanningSample, projection: Projection | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance to `sample`'s t0 and return ([K, H, 5] float64 boxes, [K, H] visible, [K] AgentType).
        projection: t0's frame of a continuing run already projected ([N, 1], `last_frames`)."""
        if not self.continues(sample):
            self._warm_up(sample)
        else:
            if projection is None:
                _, det = window_detections(sample, self.detector, self.seed, last_only=True)
            else:
                det = detect(projection, sample_rng(sample, self.seed), self.detector)
            self.window.push(det.features[det.visible[:, 0], 0], det.scores[det.visible[:, 0], 0])
        self._run = (sample.scenario_id, sample.t0_index)
        feats, vis, _ = self.window.track_rows()  # rows_of_tracks(*self.window.rows()), directly
        feats, vis, cls = keep_tracks(feats, vis, track_classes(feats, vis), self.max_tracks)
        return np.where(vis[..., None], feats, 0.0).astype(np.float64), vis, _agent_types(cls)

    def _warm_up(self, sample: PlanningSample) -> None:
        _, det = window_detections(sample, self.detector, self.seed)
        self.window = TrackWindow(det.visible.shape[1], self.tracker)
        for t in range(det.visible.shape[1]):
            seen = det.visible[:, t]
            self.window.push(det.features[seen, t], det.scores[seen, t])


def rows_together(
    tracks: list[ClosedLoopTracks], samples: list[PlanningSample]
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """`tracks[i].rows(samples[i])` for every run at once: the t0 frames of the runs that go on are
    projected in one call (`last_frames`), the same boxes as one by one."""
    going = [i for i, (t, s) in enumerate(zip(tracks, samples)) if t.continues(s)]
    projected = dict(zip(going, last_frames([samples[i] for i in going])))
    return [t.rows(s, projected.get(i)) for i, (t, s) in enumerate(zip(tracks, samples))]


def last_frames(samples: list[PlanningSample]) -> list[Projection]:
    """Each sample's agents at t0 alone, projected ([N_i, 1] arrays, as `window_detections` with
    last_only projects them), all samples in one `project_boxes_detailed` call: one frame per sample,
    padded to the most agents, so that only a sample's own agents occlude each other."""
    frames = []
    for sample in samples:
        valid = sample.agents_history_valid[:, -1] & sample.ego_history_valid[-1]
        frames.append((boxes_in_step_frames(sample)[:, -1], valid))
    most = max((len(v) for _, v in frames), default=0)
    if most == 0:
        return [project_boxes_detailed(np.zeros((0, 1, 8)), np.zeros((0, 1), dtype=bool)) for _ in samples]
    boxes = np.zeros((len(samples), most, 8))
    valid = np.zeros((len(samples), most), dtype=bool)
    for k, (b, v) in enumerate(frames):
        boxes[k, : len(v)], valid[k, : len(v)] = b, v
    joint = project_boxes_detailed(boxes, valid, object_axis=1)
    return [
        Projection(**{f.name: getattr(joint, f.name)[k, : len(v), None] for f in fields(Projection)})
        for k, (_, v) in enumerate(frames)
    ]


class PerceptionReport:
    """What the detector model and tracker did over many samples: identity switches, and objects in
    view and missed by distance bin. Each sample's window is tracked from a fresh tracker, so overlapping
    windows count a switch once per window that holds it."""

    def __init__(self) -> None:
        self.samples = 0
        self.id_switches = 0
        self.shown = np.zeros(len(DISTANCE_BINS) - 1, dtype=np.int64)
        self.missed = np.zeros(len(DISTANCE_BINS) - 1, dtype=np.int64)

    def add(self, tracked: TrackedBoxes) -> None:
        self.samples += 1
        self.id_switches += tracked.id_switches
        self.shown += tracked.shown
        self.missed += tracked.missed

    def to_dict(self) -> dict:
        """JSON-ready: samples, id_switches, and per bin its edges (m), objects in view and missed."""
        edges = [float(e) if np.isfinite(e) else None for e in DISTANCE_BINS]
        bins = [
            {"from_m": edges[i], "to_m": edges[i + 1], "shown": int(self.shown[i]), "missed": int(self.missed[i])}
            for i in range(len(self.shown))
        ]
        return {"samples": self.samples, "id_switches": self.id_switches, "miss_by_distance": bins}

    def text(self) -> str:
        lines = [f"tracker identity switches: {self.id_switches} in {self.samples} sample windows"]
        lines.append("detector model misses by distance:")
        for b in self.to_dict()["miss_by_distance"]:
            upper = f"{b['to_m']:.0f} m" if b["to_m"] is not None else "beyond"
            rate = f"{b['missed'] / b['shown']:.1%}" if b["shown"] else "-"
            lines.append(f"  {b['from_m']:.0f} - {upper}: {rate} of {b['shown']} boxes in view missed")
        return "\n".join(lines)


def _last_visible(visible: np.ndarray) -> np.ndarray:
    """[N] index of each row's last visible step (0 for rows never visible)."""
    h = visible.shape[1]
    return np.where(visible.any(axis=1), h - 1 - np.argmax(visible[:, ::-1], axis=1), 0)
