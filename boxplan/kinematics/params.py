"""Vehicle parameters and drivability limits (defaults: nuPlan's Chrysler Pacifica and comfort bounds)."""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, TypeVar

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


@dataclass(frozen=True)
class VehicleParams:
    """Ego geometry in metres. The bicycle model's reference point is the rear axle."""

    width: float = 2.297
    front_length: float = 4.049
    """Rear axle to front bumper."""
    rear_length: float = 1.127
    """Rear axle to rear bumper."""
    rear_axle_to_center: float = 1.461
    wheelbase: float = 3.089
    max_steering_angle: float = math.pi / 3

    @property
    def length(self) -> float:
        return self.front_length + self.rear_length

    @property
    def kappa_max(self) -> float:
        """Largest path curvature the steering allows, tan(delta_max) / wheelbase, in 1/m."""
        return math.tan(self.max_steering_angle) / self.wheelbase


@dataclass(frozen=True)
class Limits:
    """Drivability limits. Comfort bounds are nuPlan's ego_is_comfortable thresholds."""

    max_speed: float = 30.0
    max_lon_accel: float = 2.40
    min_lon_accel: float = -4.05
    max_abs_lat_accel: float = 4.89
    max_abs_lon_jerk: float = 4.13
    max_abs_jerk: float = 8.37
    max_abs_yaw_rate: float = 0.95
    max_abs_yaw_accel: float = 1.93
    max_steering_rate: float = 0.7
    """rad/s at the road wheels (nuPlan sets none; 0.7 rad/s is a typical passenger-car actuator cap)."""


T = TypeVar("T", VehicleParams, Limits)


def from_dict(cls: type[T], values: dict[str, Any], where: str = "config") -> T:
    """Build `cls` from defaults overridden by `values`; unknown keys are refused by name."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{where}: unknown {cls.__name__} field(s) {unknown}; known: {sorted(known)}")
    for key, value in values.items():
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ValueError(f"{where}: {cls.__name__}.{key} must be a number, got {value!r}")
    return replace(cls(), **{k: float(v) for k, v in values.items()})


def load_toml(path: str | Path) -> tuple[VehicleParams, Limits]:
    """Read `[vehicle]` and `[limits]` tables from a TOML file; missing tables keep the defaults."""
    path = Path(path)
    with path.open("rb") as f:
        data = tomllib.load(f)
    vehicle = from_dict(VehicleParams, data.get("vehicle", {}), f"{path} [vehicle]")
    limits = from_dict(Limits, data.get("limits", {}), f"{path} [limits]")
    return vehicle, limits
