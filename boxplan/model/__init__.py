"""The planner network and its training loop.

PlannerNet(ModelConfig) maps a boxplan.scene.batch.Batch to a raw plan [B, T, 3]; train() fits it with
boxplan.losses.PlanningLoss; checkpoints are plain, weights-only files.
"""

from boxplan.model.checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint
from boxplan.model.config import ModelConfig
from boxplan.model.data import BatchDataset, random_batch
from boxplan.model.network import PlannerNet, count_parameters, describe
from boxplan.model.perf import keep_freed_memory
from boxplan.model.train import TrainConfig, TrainResult, train

__all__ = [
    "BatchDataset",
    "CheckpointError",
    "ModelConfig",
    "PlannerNet",
    "TrainConfig",
    "TrainResult",
    "count_parameters",
    "describe",
    "keep_freed_memory",
    "load_checkpoint",
    "random_batch",
    "read_checkpoint",
    "save_checkpoint",
    "train",
]
