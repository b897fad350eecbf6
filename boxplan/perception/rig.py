"""An 8-camera surround rig laid out as nuPlan's: F0 front; L0, L1, L2 left; R0, R1, R2 right; B0 rear.

Frames. The ego frame has x forward, y left, z up, its origin on the ground below the ego box's centre
(the ego's reference point in `PlanningSample`), so a box's z is its centre's height above the ground.
A camera frame has x right, y down, z forward along the optical axis (OpenCV's convention); cameras are
mounted level (no pitch or roll) and turned by `yaw` about the ego's z axis (counter-clockwise from +x).

Default numbers (nuPlan-like, not nuPlan's calibration; override any with `dataclasses.replace` or
`Rig.with_camera`):

    camera  yaw (deg)  mount x, y, z (m)   looks
    F0          0      ( 1.00,  0.00, 1.60)  ahead
    L0        +55      ( 0.90,  0.50, 1.60)  front-left
    L1        +90      ( 0.00,  0.80, 1.60)  left
    L2       +125      (-0.90,  0.50, 1.60)  rear-left
    R0        -55      ( 0.90, -0.50, 1.60)  front-right
    R1        -90      ( 0.00, -0.80, 1.60)  right
    R2       -125      (-0.90, -0.50, 1.60)  rear-right
    B0        180      (-1.50,  0.00, 1.60)  behind

Every camera has nuPlan's image size, 1920 x 1080, and a 70 degree horizontal field of view (vertical
about 43 degrees, square pixels), so neighbouring cameras overlap by 15 to 35 degrees and the eight
cover the full circle. Intrinsics follow from the field of view: fx = fy = (W / 2) / tan(hfov / 2),
principal point at the image centre.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

CAMERA_NAMES: tuple[str, ...] = ("F0", "L0", "L1", "L2", "R0", "R1", "R2", "B0")
"""nuPlan's camera names (CAM_F0 ... without the prefix), in the rig's default order."""


@dataclass(frozen=True)
class Camera:
    """A level pinhole camera on the ego.

    name: camera name (e.g. "F0").
    yaw: optical axis heading in the ego frame, rad, counter-clockwise from +x.
    hfov: horizontal field of view, rad, in (0, pi).
    width, height: image size in pixels.
    x, y, z: mounting position in the ego frame, m (z above the ground).
    """

    name: str
    yaw: float
    hfov: float = math.radians(70.0)
    width: int = 1920
    height: int = 1080
    x: float = 0.0
    y: float = 0.0
    z: float = 1.6

    def __post_init__(self) -> None:
        if not (0.0 < self.hfov < math.pi):
            raise ValueError(f"Camera {self.name!r}: hfov must be in (0, pi) rad, got {self.hfov}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"Camera {self.name!r}: width and height must be >= 1, got {self.width}x{self.height}")

    @property
    def focal(self) -> float:
        """Focal length in pixels (fx = fy)."""
        return 0.5 * self.width / math.tan(0.5 * self.hfov)

    @property
    def vfov(self) -> float:
        """Vertical field of view, rad."""
        return 2.0 * math.atan(0.5 * self.height / self.focal)

    @property
    def K(self) -> np.ndarray:
        """[3, 3] float64 intrinsic matrix."""
        f = self.focal
        return np.array([[f, 0.0, 0.5 * self.width], [0.0, f, 0.5 * self.height], [0.0, 0.0, 1.0]])

    @property
    def position(self) -> np.ndarray:
        """[3] float64 mounting position in the ego frame."""
        return np.array([self.x, self.y, self.z], dtype=np.float64)

    @property
    def cam_from_ego_rotation(self) -> np.ndarray:
        """[3, 3] float64 R with p_cam = R @ (p_ego - position); rows: camera right, down, forward."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[s, -c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]])

    @property
    def cam_from_ego(self) -> np.ndarray:
        """[4, 4] float64 homogeneous transform taking ego-frame points to this camera's frame."""
        r = self.cam_from_ego_rotation
        t = np.eye(4)
        t[:3, :3] = r
        t[:3, 3] = -r @ self.position
        return t

    def project(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pinhole projection of ego-frame points.

        points_ego: [..., 3] float. Returns (uv [..., 2] pixels, depth [...] m along the optical axis);
        uv is meaningless where depth <= 0.
        """
        p = (np.asarray(points_ego, dtype=np.float64) - self.position) @ self.cam_from_ego_rotation.T
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = self.focal * p[..., :2] / z[..., None] + np.array([0.5 * self.width, 0.5 * self.height])
        return uv, z


def _default_cameras() -> tuple[Camera, ...]:
    d = math.radians
    return (
        Camera("F0", d(0.0), x=1.00, y=0.00),
        Camera("L0", d(55.0), x=0.90, y=0.50),
        Camera("L1", d(90.0), x=0.00, y=0.80),
        Camera("L2", d(125.0), x=-0.90, y=0.50),
        Camera("R0", d(-55.0), x=0.90, y=-0.50),
        Camera("R1", d(-90.0), x=0.00, y=-0.80),
        Camera("R2", d(-125.0), x=-0.90, y=-0.50),
        Camera("B0", d(180.0), x=-1.50, y=0.00),
    )


@dataclass(frozen=True)
class Rig:
    """A set of cameras with unique names (default: the nuPlan-like 8-camera rig above)."""

    cameras: tuple[Camera, ...] = field(default_factory=_default_cameras)

    def __post_init__(self) -> None:
        names = [c.name for c in self.cameras]
        if not names:
            raise ValueError("Rig.cameras must hold at least one Camera")
        if len(set(names)) != len(names):
            raise ValueError(f"Rig.cameras must have unique names, got {names}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def index(self, name: str) -> int:
        """Position of camera `name` in `cameras`."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no camera {name!r} in the rig (cameras: {list(self.names)})") from None

    def camera(self, name: str) -> Camera:
        return self.cameras[self.index(name)]

    def with_camera(self, name: str, **changes: object) -> Rig:
        """A copy with camera `name` changed, e.g. `rig.with_camera("F0", hfov=math.radians(60))`."""
        i = self.index(name)
        cams = list(self.cameras)
        cams[i] = dataclasses.replace(cams[i], **changes)
        return Rig(tuple(cams))

    def arrays(self) -> RigArrays:
        """The rig packed as arrays for vectorised projection."""
        cams = self.cameras
        return RigArrays(
            yaw=np.array([c.yaw for c in cams]),
            hfov=np.array([c.hfov for c in cams]),
            vfov=np.array([c.vfov for c in cams]),
            position=np.array([c.position for c in cams]),
            focal=np.array([c.focal for c in cams]),
            size=np.array([[c.width, c.height] for c in cams], dtype=np.float64),
        )


@dataclass(frozen=True)
class RigArrays:
    """C cameras as float64 arrays: yaw [C], hfov [C], vfov [C] (rad), position [C, 3] (m, ego frame),
    focal [C] (px), size [C, 2] (width, height px); principal points are the image centres, size / 2."""

    yaw: np.ndarray
    hfov: np.ndarray
    vfov: np.ndarray
    position: np.ndarray
    focal: np.ndarray
    size: np.ndarray
