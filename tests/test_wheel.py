"""The wheel: `pip wheel .` holds the package's modules and nothing else (no caches, no data, nothing
stale), and installed into a fresh venv it runs `boxplan --version` and plans from outside the source
tree. The venv borrows this one's installed dependencies through a .pth file (torch is not installed
twice); boxplan itself comes from the wheel alone."""

from __future__ import annotations

import inspect
import subprocess
import sys
import sysconfig
import textwrap
import zipfile
from pathlib import Path

import pytest

import boxplan
from tests.conftest import REPO, straight_scenario

pytestmark = pytest.mark.slow

PLAN = """
import sys
from pathlib import Path

import numpy as np
import torch

import boxplan
from boxplan.model import ModelConfig, PlannerNet
from boxplan.planner import Planner
from boxplan.refine import QPRefiner
from boxplan.scene.features import FeatureConfig
from boxplan.scene.scenario import AgentType, MapFeature, MapType, Scenario

assert Path(boxplan.__file__).is_relative_to(Path(sys.prefix)), boxplan.__file__
{scenario}
torch.manual_seed(0)
planner = Planner(PlannerNet(ModelConfig(hidden=32, context=32, heads=2)), FeatureConfig(), refiner=QPRefiner())
plan = planner.plan((straight_scenario(steps=60), 2.5))
assert plan.trajectory.shape == (80, 3) and np.isfinite(plan.trajectory).all(), plan.trajectory.shape
assert plan.controls.shape == (2,) and np.isfinite(plan.controls).all()
print("planned", plan.status, "from", boxplan.__file__)
"""


def run(args: list[str], cwd: Path) -> str:
    done = subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{' '.join(map(str, args))}:\n{done.stdout}\n{done.stderr}"
    return done.stdout


def source_modules() -> list[str]:
    package = REPO / "boxplan"
    return sorted(p.relative_to(REPO).as_posix() for p in package.rglob("*.py") if "__pycache__" not in p.parts)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dist")
    run([sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "-q", "-w", str(out)], cwd=out)
    (path,) = out.glob("boxplan-*.whl")
    return path


def test_the_wheel_holds_the_modules_and_nothing_else(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    package = sorted(n for n in names if not n.startswith(f"boxplan-{boxplan.__version__}.dist-info/"))
    assert package == source_modules()  # no __pycache__, numba caches, data files or stale modules
    metadata = zipfile.ZipFile(wheel).read(f"boxplan-{boxplan.__version__}.dist-info/METADATA").decode()
    assert "Provides-Extra: sim" in metadata and "Provides-Extra: all" in metadata


def test_the_installed_wheel_runs_and_plans_outside_the_source_tree(wheel: Path, tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp_path)
    python = venv / "bin" / "python"
    site = Path(run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], tmp_path).strip())
    (site / "borrowed.pth").write_text(sysconfig.get_path("purelib") + "\n")  # dependencies, not boxplan
    run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(wheel)], tmp_path)
    away = tmp_path / "elsewhere"
    away.mkdir()
    assert run([str(venv / "bin" / "boxplan"), "--version"], away).strip() == boxplan.__version__
    script = away / "plan.py"
    script.write_text(PLAN.format(scenario=textwrap.dedent(inspect.getsource(straight_scenario))))
    assert "planned" in run([str(python), str(script)], away)
