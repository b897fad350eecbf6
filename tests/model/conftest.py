"""Model tests run on one torch thread: the machine's cores are shared, and extra OpenMP threads only
slow these small models down."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
