"""Print the core dependencies of pyproject.toml pinned at their lowest declared versions, one
requirement a line (`numpy>=1.24` -> `numpy==1.24`), for `make test-floor` to install."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import tomllib

LOWEST = re.compile(r"^\s*([A-Za-z0-9_.\-]+)\s*([^;]*?)\s*(;.*)?$")


def floor(requirement: str) -> str:
    """`name>=X,<Y; marker` -> `name==X; marker`; a requirement without a lower bound is refused."""
    name, spec, marker = LOWEST.match(requirement).groups()
    lows = [part.strip()[2:] for part in spec.split(",") if part.strip().startswith(">=")]
    if len(lows) != 1:
        raise SystemExit(f"pyproject.toml: {requirement!r} declares no single lower bound (>=) to test")
    return f"{name}=={lows[0]}" + (f" {marker}" if marker else "")


def main() -> int:
    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    for requirement in tomllib.loads(pyproject.read_text())["project"]["dependencies"]:
        print(floor(requirement))
    return 0


if __name__ == "__main__":
    sys.exit(main())
