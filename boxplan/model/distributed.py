"""Distributed data parallel plumbing for training under `torchrun --nproc_per_node N`.

torchrun sets RANK, WORLD_SIZE and LOCAL_RANK (and MASTER_ADDR / MASTER_PORT); with WORLD_SIZE > 1
we join the process group: `nccl` when training on CUDA (one GPU per local rank), `gloo` on CPU.
Without those variables (or with WORLD_SIZE = 1) training runs as a single process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistContext:
    """Where this process stands: rank among world_size processes, and the device it trains on."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    owns_group: bool = False
    """True when setup_distributed created the process group (and teardown should destroy it)."""

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError as e:
        raise ValueError(f"environment variable {name} must be an integer, got {value!r}") from e


def resolve_device(device: str, local_rank: int = 0) -> torch.device:
    """'auto' (CUDA when available), 'cpu' or 'cuda' -> the device of this process."""
    if device not in ("auto", "cpu", "cuda"):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda', got {device!r}")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("device 'cuda' asked for, but CUDA is not available")
        return torch.device("cuda", local_rank % max(1, torch.cuda.device_count()))
    return torch.device("cpu")


def setup_distributed(device: str = "auto") -> DistContext:
    """Join the process group when launched by torchrun with WORLD_SIZE > 1; else a single process."""
    world = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    dev = resolve_device(device, local_rank)
    if world <= 1:
        return DistContext(device=dev)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    owns = False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo", rank=rank, world_size=world)
        owns = True
    return DistContext(rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=local_rank,
                       device=dev, owns_group=owns)


def teardown_distributed(ctx: DistContext) -> None:
    """Destroy the process group if setup_distributed created it."""
    if ctx.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()


def all_reduce_sum(t: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    """Sum of `t` over all ranks (in place; `t` itself when single-process)."""
    if ctx.distributed:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t


def rank_share(global_indices: np.ndarray, ctx: DistContext) -> np.ndarray:
    """This rank's contiguous, equal share of one global batch.

    The global batch size must be a multiple of the world size: DDP averages per-rank gradients, so
    each rank's loss (a mean over its share) averages to the global-batch mean only when the shares
    are equal.
    """
    n = len(global_indices)
    if n % ctx.world_size:
        raise ValueError(f"a global batch of {n} cannot be split equally over {ctx.world_size} processes")
    share = n // ctx.world_size
    return global_indices[ctx.rank * share : (ctx.rank + 1) * share]
