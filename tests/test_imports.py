"""Imports in layers: the planner API loads no simulator, reference solver, plotting or log-format
library and changes nothing in the process; a part whose extra is missing says how to install it."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from boxplan.extras import EXTRAS, MissingExtra, install_line, require

HEAVY = (
    "highway_env", "gymnasium", "pygame", "cvxpy", "qpsolvers", "clarabel", "matplotlib", "pandas", "pyarrow", "cv2",
)  # fmt: skip
API = ("boxplan.planner", "boxplan.refine", "boxplan.kinematics", "boxplan.model")

PROBE = """
import json, os, sys
before = dict(os.environ)
for name in {modules!r}:
    __import__(name)
after = dict(os.environ)
changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
print(json.dumps({{"loaded": sorted(m for m in {heavy!r} if m in sys.modules), "changed": changed}}))
"""


def fresh_import(*modules: str) -> dict:
    """Import `modules` in a new interpreter; which heavy modules it loaded and which variables changed."""
    code = PROBE.format(modules=list(modules), heavy=list(HEAVY))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_the_planner_api_loads_nothing_heavy_and_leaves_the_environment_alone() -> None:
    result = fresh_import(*API)
    assert result == {"loaded": [], "changed": []}


def test_log_replay_and_open_loop_load_no_simulator_or_solver_of_reference() -> None:
    result = fresh_import("boxplan.eval.runner", "boxplan.eval.evaluate", "boxplan.scene.readers")
    assert not set(result["loaded"]) & {"highway_env", "gymnasium", "pygame", "cvxpy", "qpsolvers", "matplotlib"}
    assert result["changed"] == []


def test_the_simulator_changes_no_environment_variable_when_imported() -> None:
    pytest.importorskip("highway_env", reason=install_line("sim"))
    result = fresh_import("boxplan.scene.highway_env_world")
    assert "highway_env" in result["loaded"] and result["changed"] == []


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
        require("av2")
    assert set(EXTRAS) == {"sim", "av2", "reference", "report", "ray"}
