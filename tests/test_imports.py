"""Imports in layers: the planner API loads no simulator, reference solver, plotting or log-format
library and changes nothing in the process; a part whose extra is missing says how to install it."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from boxplan.extras import EXTRAS, MissingExtra, install_line, require

HEAVY = (
    "highway_env", "gymnasium", "pygame", "cvxpy", "qpsolvers", "clarabel", "matplotlib", "pandas", "pyarrow", "cv2",
    "ray",
)  # fmt: skip
API = ("boxplan.planner", "boxplan.refine", "boxplan.kinematics", "boxplan.model")

# `setup` runs first (what may change the process before boxplan is imported); then the environment
# after the import is compared with the one before, and the core libraries' process-wide settings. The
# interpreter starts from a bare environment (BARE_ENV), so a variable an import sets cannot hide behind
# the same value in the parent's; a write the import puts back (a library's own, undone) is no change.
PROBE = """
import json, os, sys
import numba, numpy, torch
{setup}
def settings():
    matmul = torch.backends.mkldnn.matmul
    return {{
        "torch threads": torch.get_num_threads(),
        "torch interop threads": torch.get_num_interop_threads(),
        "torch default dtype": str(torch.get_default_dtype()),
        "torch deterministic": torch.are_deterministic_algorithms_enabled(),
        "oneDNN fp32 precision": getattr(matmul, "fp32_precision", None),
        "numba threads": numba.get_num_threads(),
        "numba threading layer": numba.config.THREADING_LAYER,
        "numpy errors": numpy.geterr(),
        "numpy print": numpy.get_printoptions()["precision"],
    }}
before, settings_before = dict(os.environ), settings()
for name in {modules!r}:
    __import__(name)
after, settings_after = dict(os.environ), settings()
changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
print(json.dumps({{
    "loaded": sorted(m for m in {heavy!r} if m in sys.modules),
    "environ": changed,
    "settings": sorted(k for k in settings_before if settings_before[k] != settings_after[k]),
    {extra}
}}))
"""


def bare_env() -> dict[str, str]:
    """The variables an interpreter needs to find its tools and boxplan's caches, and no others."""
    keep = ("PATH", "HOME", "TMPDIR", "VIRTUAL_ENV", "PYTHONPATH")
    return {k: v for k, v in os.environ.items() if k in keep or k.startswith("NUMBA_")}


def fresh_import(*modules: str, setup: str = "", extra: str = "") -> dict:
    """Import `modules` in a new interpreter (after `setup`): which heavy modules it loaded, which
    environment variables it wrote, which core-library settings it changed (and `extra`'s entries)."""
    code = PROBE.format(modules=list(modules), heavy=list(HEAVY), setup=setup, extra=extra)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=bare_env())
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_the_planner_api_loads_nothing_heavy_and_leaves_the_process_alone() -> None:
    result = fresh_import(*API)
    assert result == {"loaded": [], "environ": [], "settings": []}


def test_log_replay_open_loop_and_the_cli_load_no_simulator_or_solver_of_reference() -> None:
    result = fresh_import("boxplan.eval.runner", "boxplan.eval.evaluate", "boxplan.scene.readers", "boxplan.cli")
    assert not set(result["loaded"]) & {"highway_env", "gymnasium", "pygame", "cvxpy", "qpsolvers", "matplotlib", "ray"}
    assert result["environ"] == [] and result["settings"] == []


IDM_SETUP = """
import highway_env  # it sets PYGAME_HIDE_SUPPORT_PROMPT itself when imported, before anything here
from highway_env.vehicle.behavior import IDMVehicle
idm_before = {k: v for k, v in vars(IDMVehicle).items() if k.isupper()}
"""


def test_the_simulator_adapter_changes_neither_the_environment_nor_highway_envs_classes() -> None:
    pytest.importorskip("highway_env", reason=install_line("sim"))
    idm_changed = '"idm": sorted(k for k, v in vars(IDMVehicle).items() if k.isupper() and idm_before.get(k) != v)'
    result = fresh_import("boxplan.scene.highway_env_world", setup=IDM_SETUP, extra=idm_changed)
    assert "highway_env" in result["loaded"]
    assert result["environ"] == [] and result["settings"] == [] and result["idm"] == []
    # and from a process that never imported highway-env, whose own import writes the environment
    assert fresh_import("boxplan.scene.highway_env_world")["environ"] == []


BLOCKED = """
import sys
sys.modules[{module!r}] = None  # as if it were not installed
try:
    {code}
except ModuleNotFoundError as e:
    print(type(e).__name__, e)
"""


@pytest.mark.parametrize(
    ("module", "code", "extra"),
    [
        ("highway_env", "import boxplan.scene.highway_env_world", "sim"),
        ("pandas", "import boxplan.scene.readers.av2 as m; m.read_av2_motion_forecasting('scenario_x.parquet')", "av2"),
        ("matplotlib", "import boxplan.eval.report.plots", "report"),
        ("cvxpy", "import boxplan.refine.reference", "reference"),
        ("ray", "import boxplan.eval.ray_pool as m; m.connected(None, 1).__enter__()", "ray"),
    ],
)
def test_a_missing_extra_names_its_pip_line(module: str, code: str, extra: str) -> None:
    done = subprocess.run([sys.executable, "-c", BLOCKED.format(module=module, code=code)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("MissingExtra") and f"pip install 'boxplan[{extra}]'" in done.stdout, done.stdout


def test_require_names_what_is_missing(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    with pytest.raises(MissingExtra, match=r"needs pyarrow, which is not installed: pip install 'boxplan\[av2\]'"):
        require("av2", "pyarrow")
    monkeypatch.setitem(sys.modules, "pandas", None)
    with pytest.raises(MissingExtra, match=r"needs pandas, pyarrow, which are not installed: pip install 'boxplan\[av2\]'"):
        require("av2")
    assert set(EXTRAS) == {"sim", "av2", "reference", "report", "ray"}
