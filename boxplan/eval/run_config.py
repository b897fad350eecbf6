"""What a closed-loop run drives with, from one TOML file: `[vehicle]`, `[limits]`, `[refine]`, `[guard]`.

    [vehicle]          # boxplan.kinematics.VehicleParams fields (log replay's ego)
    wheelbase = 2.9
    [limits]           # boxplan.kinematics.Limits fields (the refiner's and the report's limits)
    max_speed = 25.0
    [refine]           # QPRefiner's keyword settings: sqp_passes, backend, margin, time_limit, ...
    sqp_passes = 2
    [refine.weights]   # boxplan.refine.RefineWeights fields
    jerk = 2.0
    [guard]            # boxplan.guard.GuardConfig fields, and enabled = false to plan without the guard
    headway = 1.5

`simulate`, `report` and `demo` read it (`--config`); each run folder's run.json records the result
in full (`RunConfig.record`), with the package version, so the run can be repeated from its folder.
Unknown tables and keys are refused by name. highway-env drives its own car, so a `[vehicle]` table
applies to log replay only and is refused for a highway-env run.
"""

from __future__ import annotations

import inspect
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import boxplan
from boxplan.checks import read_toml
from boxplan.guard import GuardConfig
from boxplan.kinematics.params import Limits, VehicleParams, from_dict

TABLES = ("vehicle", "limits", "refine", "guard")
# QPRefiner arguments that the run sets itself: the vehicle and limits above, the plan's horizon and step.
_FIXED = ("self", "params", "limits", "horizon", "dt")


@dataclass(frozen=True)
class RunConfig:
    """vehicle: log replay's ego (None: nuPlan's default, VehicleParams()); limits: the refiner's and
    the report's; refine: QPRefiner keyword settings, `weights` a dict of RefineWeights fields; guard:
    the planner's yield guard (None: planned without it)."""

    vehicle: VehicleParams | None = None
    limits: Limits = Limits()
    refine: dict[str, Any] = field(default_factory=dict)
    guard: GuardConfig | None = GuardConfig()

    def __post_init__(self) -> None:
        refine_settings(self.refine, "RunConfig.refine")  # refused by name before any run starts

    @classmethod
    def from_toml(cls, path: str | Path) -> RunConfig:
        data = read_toml(path)
        unknown = sorted(set(data) - set(TABLES))
        if unknown:
            raise ValueError(f"{path}: unknown table(s) {unknown}; a run config has {list(TABLES)}")
        for name in TABLES:
            if not isinstance(data.get(name, {}), dict):
                raise ValueError(f"{path}: [{name}] must be a table")
        vehicle = from_dict(VehicleParams, data["vehicle"], f"{path} [vehicle]") if "vehicle" in data else None
        limits = from_dict(Limits, data.get("limits", {}), f"{path} [limits]")
        refine = dict(data.get("refine", {}))
        refine_settings(refine, f"{path} [refine]")
        return cls(vehicle, limits, refine, guard_config(data.get("guard", {}), f"{path} [guard]"))

    def vehicle_for(self, highway: bool, default: VehicleParams) -> VehicleParams:
        """The ego's parameters: highway-env's own car (`default`) or log replay's (the config's)."""
        if highway and self.vehicle is not None:
            raise ValueError("[vehicle]: highway-env drives its own car; a [vehicle] table applies to log replay only")
        return default if self.vehicle is None else self.vehicle

    def refiner(self, params: VehicleParams, horizon: int = 80, dt: float = 0.1):  # noqa: ANN201
        """The QPRefiner these settings describe, for `params`."""
        from boxplan.refine import QPRefiner

        return QPRefiner(params, self.limits, horizon, dt, **refine_settings(self.refine, "[refine]"))

    def record(self, params: VehicleParams, refine: bool) -> dict[str, Any]:
        """What run.json keeps: the vehicle and limits driven with, every refiner setting (defaults
        filled in; None without the refiner) and the package version."""
        return {
            "boxplan_version": boxplan.__version__,
            "vehicle": asdict(params),
            "limits": asdict(self.limits),
            "refine": full_refine_settings(self.refine) if refine else None,
            "guard": None if self.guard is None else asdict(self.guard),
        }


def guard_config(values: dict[str, Any], where: str) -> GuardConfig | None:
    """The GuardConfig of a [guard] table (`enabled = false`: None); unknown keys refused by name."""
    values = dict(values)
    enabled = values.pop("enabled", True)
    if not isinstance(enabled, bool):
        raise ValueError(f"{where}: enabled must be true or false, got {enabled!r}")
    return from_dict(GuardConfig, values, where) if enabled else None  # type: ignore[type-var]


def _refiner_parameters() -> dict[str, inspect.Parameter]:
    from boxplan.refine import QPRefiner

    params = inspect.signature(QPRefiner.__init__).parameters
    return {k: p for k, p in params.items() if k not in _FIXED}


def refine_settings(values: dict[str, Any], where: str) -> dict[str, Any]:
    """QPRefiner keyword arguments from a [refine] table; unknown keys and weights refused by name."""
    from boxplan.refine import RefineWeights

    known = _refiner_parameters()
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ValueError(f"{where}: unknown refiner setting(s) {unknown}; known: {sorted(known)}")
    settings = dict(values)
    if "weights" in settings:
        if not isinstance(settings["weights"], dict):
            raise ValueError(f"{where}: weights must be a table of RefineWeights fields")
        names = {f.name for f in fields(RefineWeights)}
        bad = sorted(set(settings["weights"]) - names)
        if bad:
            raise ValueError(f"{where}.weights: unknown field(s) {bad}; known: {sorted(names)}")
        settings["weights"] = RefineWeights(**settings["weights"])
    return settings


def full_refine_settings(values: dict[str, Any]) -> dict[str, Any]:
    """Every QPRefiner setting, the table's values over the defaults, as plain data."""
    settings = {k: p.default for k, p in _refiner_parameters().items()}
    settings.update(refine_settings(values, "[refine]"))
    return {k: asdict(v) if hasattr(v, "__dataclass_fields__") else v for k, v in settings.items()}
