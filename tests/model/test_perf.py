"""keep_freed_memory: applied on glibc, and the network computes the same after it."""

from __future__ import annotations

import platform

import pytest
import torch

from boxplan.model import PlannerNet, keep_freed_memory, random_batch
from tests.model.helpers import tiny_config


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_keep_freed_memory_applies_and_leaves_outputs_unchanged():
    net = PlannerNet(tiny_config(hidden=256, context=128, heads=8)).eval()
    batch = random_batch(1, agents=64, map_elements=128, history=21, points=20, horizon=20, seed=0)
    with torch.inference_mode():
        before = net(batch)
        assert keep_freed_memory() is True
        for _ in range(3):
            after = net(batch)
    # (its effect, fewer page faults per forward, is a speed matter: bench/model.py measures it)
    assert torch.equal(before, after)
