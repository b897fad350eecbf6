"""The floor check's reading of pyproject.toml (.ci/floors.py): every declared dependency has one lower
bound, `boxplan[...]` groups expand to their extras' lines, and installed versions compare by release."""

from __future__ import annotations

import importlib.util

import pytest
import tomllib

from tests.conftest import REPO

_spec = importlib.util.spec_from_file_location("floors", REPO / ".ci" / "floors.py")
floors = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(floors)

PROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]


def test_a_requirement_is_pinned_at_its_lower_bound() -> None:
    assert floors.floor("torch>=2.13,<2.15") == ("torch", "2.13", "")
    assert floors.floor("tomli>=2.0; python_version < '3.11'") == ("tomli", "2.0", "; python_version < '3.11'")
    for unbounded in ("numpy", "numpy<3", "numpy==1.24", "numpy>=1.24,>=1.25"):
        with pytest.raises(SystemExit, match="declares no single lower bound"):
            floors.floor(unbounded)


def test_every_declared_dependency_has_a_floor_and_dev_expands_to_every_extra() -> None:
    declared = floors.groups(PROJECT)
    dev = floors.expand(["dev"], declared, "boxplan")
    names = [floors.floor(line)[0] for line in dev]  # SystemExit for a dependency without a floor
    assert "boxplan" not in names and len(names) == len(set(names))
    extras = [line for name, lines in declared.items() if name not in ("core", "all", "dev") for line in lines]
    assert set(extras) <= set(dev)  # [dev] = [all] (every extra) + [test] + its tools
    assert [floors.floor(line)[0] for line in floors.expand(["core"], declared, "boxplan")][:2] == ["torch", "numpy"]
    with pytest.raises(SystemExit, match="no dependency group 'nope'"):
        floors.expand(["nope"], declared, "boxplan")


def test_versions_compare_by_release_numbers() -> None:
    assert floors.release("2.13.0+cpu") == floors.release("2.13") == (2, 13)
    assert floors.release("4.8.0.76") == (4, 8, 0, 76) != floors.release("4.8.0.74")
    assert floors.release("1.24.0") != floors.release("1.24.4")
