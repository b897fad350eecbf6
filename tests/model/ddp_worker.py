"""Run by test_train.py under `python -m torch.distributed.run --nproc_per_node 2`: the tiny training
case of tests/model/helpers.py, written to the folder given as the first argument (by rank 0)."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repo root, for tests.model.helpers

from boxplan.model import train  # noqa: E402
from tests.model.helpers import training_case  # noqa: E402

if __name__ == "__main__":
    torch.set_num_threads(1)
    config, data = training_case()
    train(config, data, sys.argv[1], progress=False)
