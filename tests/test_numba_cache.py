"""numba's kernel cache on a read-only install: boxplan imports (and plans) with a private cache folder,
and changes nothing where numba has a place of its own."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import boxplan
from boxplan import numba_cache

PACKAGE = Path(boxplan.__file__).resolve().parent


def _run(code: str, env: dict[str, str] | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env)


def test_a_writable_checkout_changes_nothing():
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    code = ("import sys, boxplan; print('numba' in sys.modules); import boxplan.kinematics; "
            "from numba.core import config; print(repr(config.CACHE_LOCATOR_CLASSES), repr(config.CACHE_DIR))")
    run = _run(code, env)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["False", "''", "''"]
    assert numba_cache.in_tree_writable()


def test_the_locator_serves_boxplan_files_only():
    from boxplan._numba_locator import BoxplanCacheLocator

    def f():
        return 1

    assert BoxplanCacheLocator.from_function(f, str(Path(shutil.__file__))) is None
    inside = BoxplanCacheLocator.from_function(f, str(PACKAGE / "kinematics" / "control.py"))
    assert inside is not None and inside.get_cache_path().startswith(str(inside._cache_path))


def test_a_shared_folder_others_may_write_is_not_used(tmp_path, monkeypatch):
    from boxplan import _numba_locator

    monkeypatch.setattr(_numba_locator.tempfile, "tempdir", str(tmp_path))
    shared = tmp_path / f"boxplan-numba-{os.getuid()}"
    shared.mkdir()
    shared.chmod(0o777)
    chosen = _numba_locator.private_cache_dir.__wrapped__()
    assert chosen != shared and chosen.parent == tmp_path and (chosen.stat().st_mode & 0o777) == 0o700
    shared.chmod(0o700)
    assert _numba_locator.private_cache_dir.__wrapped__() == shared


def _read_only_install(tmp_path: Path, script: str) -> subprocess.CompletedProcess:
    """Run `script` against a copy of the package on a read-only bind mount, with a read-only home."""
    if shutil.which("unshare") is None:
        pytest.skip("unshare is not available to make a read-only mount")
    root = tmp_path / "ro"
    (root / "home").mkdir(parents=True)
    shutil.copytree(PACKAGE, root / "boxplan", ignore=shutil.ignore_patterns("__pycache__"))
    (tmp_path / "tmp").mkdir(exist_ok=True)
    (tmp_path / "script.py").write_text(script)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_", "XDG_"))}
    env.update(HOME=str(root / "home"), TMPDIR=str(tmp_path / "tmp"), PYTHONPATH=str(root))
    inner = f"mount --bind -o ro {root} {root} && {sys.executable} {tmp_path / 'script.py'}"
    probe = subprocess.run(["unshare", "-rm", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot make a mount namespace here: {probe.stderr.decode().strip()}")
    return subprocess.run(["unshare", "-rm", "sh", "-c", inner], capture_output=True, text=True, env=env,
                          timeout=900, cwd=tmp_path)


def test_a_read_only_install_imports(tmp_path):
    script = ("import boxplan, boxplan.kinematics, boxplan.refine, boxplan.model\n"
              "from numba.core import config\n"
              "print(boxplan.__file__)\nprint(config.CACHE_LOCATOR_CLASSES.split(',')[-1])\n")
    run = _read_only_install(tmp_path, script)
    assert run.returncode == 0, run.stderr[-3000:]
    where, locator = run.stdout.split()
    assert where.startswith(str(tmp_path / "ro")) and locator == numba_cache.LOCATOR
    assert not any((tmp_path / "ro" / "boxplan").rglob("*.nbi"))


@pytest.mark.slow
def test_a_read_only_install_plans_and_reuses_its_cache(tmp_path):
    script = ("import time, numpy as np\nfrom boxplan.refine import QPRefiner\n"
              "raw = np.stack([np.linspace(0.5, 40, 80), np.zeros(80), np.zeros(80)], -1)\n"
              "t = time.perf_counter()\nout = QPRefiner().refine(raw, np.array([5.0, 0, 0, 0, 0]))\n"
              "print(out.status[0].value, time.perf_counter() - t)\n")
    first = _read_only_install(tmp_path, script)
    assert first.returncode == 0, first.stderr[-3000:]
    assert first.stdout.split()[0] in ("solved", "solved_relaxed")
    cached = list((tmp_path / "tmp" / f"boxplan-numba-{os.getuid()}").rglob("*.nbi"))
    assert cached, "no kernel was cached in the private folder"
    shutil.rmtree(tmp_path / "ro")
    second = _read_only_install(tmp_path, script)
    assert second.returncode == 0, second.stderr[-3000:]
    assert float(second.stdout.split()[1]) < float(first.stdout.split()[1]) / 3  # loaded, not compiled
