"""The paper's agent input: each agent's 3D box, seen from the ego's own pose at every history step
through the 8-camera rig, as a 2D mosaic box (class, x_tl, y_tl, w, h). Scene calls perception, never
the other way round."""

from __future__ import annotations

import zlib

import numpy as np

from boxplan.perception.noise import NoiseConfig, apply_noise
from boxplan.perception.projection import project_boxes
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
        rng = np.random.default_rng([seed, zlib.crc32(sample.scenario_id.encode()), sample.t0_index])
        noisy = apply_noise(features, visible, noise, rng)
        current = noisy.track_ids == noisy.track_ids[np.arange(len(visible)), _last_visible(noisy.visible)][:, None]
        features, visible = noisy.features, noisy.visible & current
    return np.where(visible[..., None], features, 0.0).astype(np.float64), visible


def _last_visible(visible: np.ndarray) -> np.ndarray:
    """[N] index of each row's last visible step (0 for rows never visible)."""
    h = visible.shape[1]
    return np.where(visible.any(axis=1), h - 1 - np.argmax(visible[:, ::-1], axis=1), 0)
