"""VehicleParams and Limits: nuPlan defaults, TOML overrides, refusal of unknown or non-numeric keys."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from boxplan.kinematics import Limits, VehicleParams, load_toml
from boxplan.kinematics.params import from_dict


def test_defaults_are_nuplan_pacifica_and_comfort_bounds() -> None:
    p = VehicleParams()
    assert (p.width, p.front_length, p.rear_length, p.rear_axle_to_center, p.wheelbase) == (
        2.297, 4.049, 1.127, 1.461, 3.089,
    )
    assert p.length == pytest.approx(5.176)
    assert p.max_steering_angle == pytest.approx(math.pi / 3)
    assert p.kappa_max == pytest.approx(math.tan(math.pi / 3) / 3.089)
    lim = Limits()
    assert (lim.max_lon_accel, lim.min_lon_accel, lim.max_abs_lat_accel) == (2.40, -4.05, 4.89)
    assert (lim.max_abs_lon_jerk, lim.max_abs_jerk, lim.max_abs_yaw_rate, lim.max_abs_yaw_accel) == (
        4.13, 8.37, 0.95, 1.93,
    )


def test_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        VehicleParams().wheelbase = 2.0  # type: ignore[misc]


def test_toml_overrides_and_keeps_other_defaults(tmp_path: Path) -> None:
    path = tmp_path / "car.toml"
    path.write_text("[vehicle]\nwheelbase = 2.7\nwidth = 2\n\n[limits]\nmax_speed = 15.0\n")
    vehicle, limits = load_toml(path)
    assert vehicle.wheelbase == 2.7 and vehicle.width == 2.0 and isinstance(vehicle.width, float)
    assert vehicle.front_length == VehicleParams().front_length
    assert vehicle.kappa_max == pytest.approx(math.tan(math.pi / 3) / 2.7)
    assert limits.max_speed == 15.0 and limits.max_lon_accel == Limits().max_lon_accel


def test_toml_missing_tables_keep_defaults(tmp_path: Path) -> None:
    path = tmp_path / "empty.toml"
    path.write_text("")
    assert load_toml(path) == (VehicleParams(), Limits())


def test_unknown_key_is_refused_by_name(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[vehicle]\nwheel_base = 2.7\n")
    with pytest.raises(ValueError, match=r"bad.toml \[vehicle\]: unknown VehicleParams field\(s\) \['wheel_base'\]"):
        load_toml(path)
    path.write_text("[limits]\nmax_jerk = 3.0\n")
    with pytest.raises(ValueError, match=r"unknown Limits field\(s\) \['max_jerk'\]"):
        load_toml(path)


def test_non_numeric_value_is_refused() -> None:
    with pytest.raises(ValueError, match=r"VehicleParams.width must be a finite number"):
        from_dict(VehicleParams, {"width": "wide"})
    with pytest.raises(ValueError, match=r"Limits.max_speed must be a finite number"):
        from_dict(Limits, {"max_speed": True})
