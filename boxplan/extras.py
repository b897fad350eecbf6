"""The optional parts of boxplan and what each needs, for a clear line when one is missing.

The core (the planner with its refiner) needs torch, numpy, scipy, numba, osqp, piqp (the refiner's
restart), shapely, OpenCV and tqdm. The rest is installed by name, `pip install 'boxplan[sim]'` and so
on, or all of it with `boxplan[all]`; each module that needs an extra calls `require` before it
imports it, so a missing package is reported with the install line instead of a bare
ModuleNotFoundError. A leaf module: nothing here imports anything heavy.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
from collections.abc import Iterator

EXTRAS: dict[str, tuple[str, ...]] = {
    "sim": ("highway_env", "gymnasium"),
    "av2": ("pandas", "pyarrow"),
    "reference": ("cvxpy", "qpsolvers", "clarabel"),
    "report": ("matplotlib",),
    "ray": ("ray",),
}
"""Each extra and the import names of the packages it installs (see pyproject.toml)."""

PURPOSE = {
    "sim": "highway-env worlds (recording, closed loop, the demo)",
    "av2": "reading Argoverse 2 logs",
    "reference": "the cvxpy reference and the qpsolvers comparisons",
    "report": "plots in reports",
    "ray": "simulations and ablations on a Ray cluster (--ray)",
}


class MissingExtra(ModuleNotFoundError):
    """A package of an optional extra is not installed; the message has the pip line that installs it."""


def install_line(extra: str) -> str:
    return f"pip install 'boxplan[{extra}]'"


def missing(extra: str, modules: tuple[str, ...] | None = None) -> list[str]:
    """The import names of `extra` (or just `modules` of it) that cannot be found."""
    names = EXTRAS[extra] if modules is None else modules
    return [name for name in names if importlib.util.find_spec(name) is None]


def require(extra: str, *modules: str) -> None:
    """Raise MissingExtra, naming what is missing and the pip line, unless `modules` (default: all of
    the extra's) are importable. Call it before importing them."""
    if extra not in EXTRAS:
        raise KeyError(f"unknown extra {extra!r}; known: {sorted(EXTRAS)}")
    absent = missing(extra, modules or None)
    if absent:
        raise MissingExtra(
            f"{PURPOSE[extra]} needs {', '.join(absent)}, which {'is' if len(absent) == 1 else 'are'} not "
            f"installed: {install_line(extra)}",
            name=absent[0],
        )


@contextlib.contextmanager
def environment_kept() -> Iterator[None]:
    """os.environ as it was before the block, whatever the block wrote: some libraries write to it when
    imported (highway-env sets PYGAME_HIDE_SUPPORT_PROMPT, OpenCV's loader LD_LIBRARY_PATH), and no
    boxplan import changes the process's environment."""
    before = dict(os.environ)
    try:
        yield
    finally:
        for key in set(os.environ) - set(before):
            del os.environ[key]
        for key, value in before.items():
            if os.environ.get(key) != value:
                os.environ[key] = value
