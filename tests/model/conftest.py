"""Model tests run on one torch thread: the machine's cores are shared, and extra OpenMP threads only
slow these small models down."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _on_one_thread(one_thread: None) -> None:  # noqa: PT004 - `one_thread` (tests/conftest.py) does the work
    """Every model test on one torch thread."""
