"""The lowest declared versions of pyproject.toml, for `make test-floor`.

    python3 .ci/floors.py core test          print the core's and the test tools' floors, pinned
    python3 .ci/floors.py sim av2 reference  print those extras' floors (`boxplan[...]` lines expanded)
    python .ci/floors.py --check core test   exit 1 unless this interpreter has exactly those versions

One requirement a line, `numpy>=1.24` -> `numpy==1.24`; a requirement without a single lower bound is
refused, so every declared dependency has a floor that the check installs. `--check` runs in the floor
venv after the installs: a later install that lifted a core package (a new extra's dependency asking
for a newer numpy) would otherwise test that newer version under the floor's name.
"""

from __future__ import annotations

import re
import sys
from importlib import metadata
from pathlib import Path

import tomllib

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"
REQUIREMENT = re.compile(r"^\s*([A-Za-z0-9_.\-]+)\s*(\[[^\]]*\])?\s*([^;]*?)\s*(;.*)?$")


def groups(project: dict) -> dict[str, list[str]]:
    """'core' (the dependencies) and each optional extra, by name -> its requirement lines."""
    return {"core": list(project["dependencies"]), **project.get("optional-dependencies", {})}


def expand(names: list[str], declared: dict[str, list[str]], package: str) -> list[str]:
    """The requirement lines of `names`, with `package[a,b]` self-references replaced by a's and b's."""
    lines: list[str] = []
    for name in names:
        if name not in declared:
            raise SystemExit(f"pyproject.toml: no dependency group {name!r}; known: {sorted(declared)}")
        for requirement in declared[name]:
            dist, extras, _, _ = REQUIREMENT.match(requirement).groups()
            if dist == package:
                lines += expand([e.strip() for e in extras.strip("[]").split(",")], declared, package)
            elif requirement not in lines:
                lines.append(requirement)
    return lines


def floor(requirement: str) -> tuple[str, str, str]:
    """`name>=X,<Y; marker` -> (name, X, marker); a requirement without one lower bound is refused."""
    name, _, spec, marker = REQUIREMENT.match(requirement).groups()
    lows = [part.strip()[2:] for part in spec.split(",") if part.strip().startswith(">=")]
    if len(lows) != 1:
        raise SystemExit(f"pyproject.toml: {requirement!r} declares no single lower bound (>=) to test")
    return name, lows[0], marker or ""


def release(version: str) -> tuple[int, ...]:
    """'2.13.0+cpu' -> (2, 13), '4.8.0.76' -> (4, 8, 0, 76): the release numbers, trailing zeros dropped."""
    parts = [int(p) for p in re.match(r"^\d+(?:\.\d+)*", version).group(0).split(".")]
    while len(parts) > 1 and parts[-1] == 0:
        parts.pop()
    return tuple(parts)


def applies(marker: str) -> bool:
    """Whether `; python_version < '3.11'` and the like hold for this interpreter."""
    from packaging.markers import Marker  # pytest's dependency: there in every venv that runs tests

    return Marker(marker.lstrip("; ")).evaluate()


def check(lines: list[str]) -> list[str]:
    """The floors this interpreter does not have, as 'name: installed X, floor Y' lines."""
    wrong = []
    for name, low, marker in map(floor, lines):
        if marker and not applies(marker):
            continue
        try:
            installed = metadata.version(name)
        except metadata.PackageNotFoundError:
            wrong.append(f"{name}: not installed, floor {low}")
            continue
        if release(installed) != release(low):
            wrong.append(f"{name}: installed {installed}, floor {low}")
    return wrong


def main(argv: list[str]) -> int:
    checking = "--check" in argv
    names = [a for a in argv if a != "--check"] or ["core"]
    project = tomllib.loads(PYPROJECT.read_text())["project"]
    lines = expand(names, groups(project), project["name"])
    if checking:
        wrong = check(lines)
        for line in wrong:
            print(f"floor check: {line}", file=sys.stderr)
        if not wrong:
            print(f"floor check: {len(lines)} requirements of {' '.join(names)} at their lowest declared versions")
        return 1 if wrong else 0
    for name, low, marker in map(floor, lines):
        print(f"{name}=={low}" + (f" {marker}" if marker else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
