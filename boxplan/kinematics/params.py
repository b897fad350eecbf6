"""Vehicle parameters and drivability limits (defaults: nuPlan's Chrysler Pacifica and comfort bounds)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, TypeVar

from boxplan.checks import float_field, read_toml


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

    def __post_init__(self) -> None:
        for name in ("width", "front_length", "wheelbase"):
            float_field(self, name, above=0.0)
        for name in ("rear_length", "rear_axle_to_center"):
            float_field(self, name, low=0.0)
        float_field(self, "max_steering_angle", above=0.0, below=math.pi / 2)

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
    hard_min_lon_accel: float = -8.0
    """m/s^2, the hardest braking the vehicle can do (about 0.8 g, an emergency stop on a dry road). A
    plan may brake past min_lon_accel (a comfort bound) down to this only where its raw plan itself
    asks to brake harder than comfort allows: safety before comfort (`boxplan.kinematics.limits`)."""
    hard_max_abs_lon_jerk: float = 20.0
    """m/s^3, how fast such a plan's braking may build up or ease (brakes reach full force in a few
    tenths of a second)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in ("min_lon_accel", "hard_min_lon_accel"):
                float_field(self, f.name, below=0.0)  # a braking bound: negative
            else:
                float_field(self, f.name, above=0.0)
        if self.hard_min_lon_accel > self.min_lon_accel:
            raise ValueError(
                f"hard_min_lon_accel: expected <= min_lon_accel ({self.min_lon_accel}), got {self.hard_min_lon_accel}"
            )
        if self.hard_max_abs_lon_jerk < self.max_abs_lon_jerk:
            raise ValueError(
                f"hard_max_abs_lon_jerk: expected >= max_abs_lon_jerk ({self.max_abs_lon_jerk}), got {self.hard_max_abs_lon_jerk}"
            )

    def hard_braking(self) -> Limits:
        """These limits with the braking ones (min_lon_accel, max_abs_lon_jerk) at the vehicle's hard
        bounds: what a plan that must brake harder than comfort is held to."""
        return replace(self, min_lon_accel=self.hard_min_lon_accel, max_abs_lon_jerk=self.hard_max_abs_lon_jerk)


T = TypeVar("T", VehicleParams, Limits)


def from_dict(cls: type[T], values: dict[str, Any], where: str = "config") -> T:
    """Build `cls` from defaults overridden by `values`; unknown keys are refused by name."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{where}: unknown {cls.__name__} field(s) {unknown}; known: {sorted(known)}")
    try:
        return replace(cls(), **values)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from e


def load_toml(path: str | Path) -> tuple[VehicleParams, Limits]:
    """Read `[vehicle]` and `[limits]` tables from a TOML file; missing tables keep the defaults."""
    data = read_toml(path)
    vehicle = from_dict(VehicleParams, data.get("vehicle", {}), f"{path} [vehicle]")
    limits = from_dict(Limits, data.get("limits", {}), f"{path} [limits]")
    return vehicle, limits
