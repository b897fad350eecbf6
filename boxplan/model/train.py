"""Training: TrainConfig from TOML, and `train(config, dataset, out_dir)`.

AdamW with a cosine learning-rate schedule stepped per optimiser step; a validation split with ADE and
FDE after every epoch; an atomic checkpoint per epoch (`epoch_0001.pt`, ... and `last.pt`) and
`history.json`; `resume=True` continues from `last.pt`.

Determinism: for a seed, the split, every epoch's shuffle and the model's initial weights are fixed
(numpy generators seeded by (seed, epoch), torch seeded before the model is built), so two CPU runs
give identical losses, and a resumed run continues exactly where the uninterrupted one would be.

Distributed data parallel: run under `torchrun --nproc_per_node N` (gloo on CPU, nccl on CUDA). The
global batch is `batch_size` samples for any N: the same global batches in the same order as a single
process, each rank taking an equal contiguous share (batch_size must be a multiple of N). DDP averages
per-rank gradients, which equals the single-process gradient of the global-batch mean loss when every
rank's loss is a mean over an equal share. Partial global batches at the end of an epoch are dropped
(for every N alike). Two caveats where the match is not exact: the imitation term is a mean over the
share's available target steps (equal per-rank counts are needed, as when targets are fully
available), and dropout draws different masks per rank. Only rank 0 writes files and shows progress.
Validation is sharded over ranks and summed.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from boxplan.checks import choice_field, float_field, int_field, read_toml
from boxplan.losses import LossWeights, PlanningLoss
from boxplan.model.augment import augment
from boxplan.model.checkpoint import (
    CheckpointError,
    check_finite,
    check_weight_shapes,
    read_checkpoint,
    save_checkpoint,
)
from boxplan.model.config import ModelConfig
from boxplan.model.distributed import (
    DistContext,
    all_reduce_sum,
    barrier,
    rank_share,
    setup_distributed,
    teardown_distributed,
)
from boxplan.model.network import PlannerNet, describe
from boxplan.scene.batch import Batch

LAST = "last.pt"
HISTORY = "history.json"


class Dataset(Protocol):
    """What training reads: boxplan.scene.cache.FeatureCache, boxplan.model.data.BatchDataset."""

    def __len__(self) -> int: ...

    def get_batch(self, indices: np.ndarray) -> Batch: ...


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on. TOML tables: [model], [train] (the fields below), [loss].

    epochs, batch_size:  passes over the training split; the global batch (split over DDP ranks).
    lr, weight_decay:    AdamW; the learning rate follows a cosine from lr to 0 over all steps.
    grad_clip:           max global gradient norm (0 = no clipping).
    seed:                split, shuffles and initial weights.
    val_fraction:        share of the data held out for validation (the paper: 8:2). When the data set
                         has `sample_keys()` ([S, 2] scenario index, t0 index), whole scenarios are
                         held out, so overlapping windows of one drive never straddle the split.
    num_workers:         DataLoader worker processes reading batches (0 = in the training process).
    device:              'auto' (CUDA when available), 'cpu' or 'cuda'.
    dt:                  plan step in seconds (for the jerk and curvature losses).
    mirror:              share of training samples mirrored (y -> -y), drawn per sample (boxplan.model.augment).
    perturb:             share of training samples whose ego starts displaced, up to `perturb_offset` m
                         sideways and `perturb_yaw` rad, with a target that recovers onto the logged path
                         within `recovery_s` seconds (ChauffeurNet).
    history_dropout:     share of training samples whose ego past is hidden, only t0 kept (PlanTF).
    The three draw from a generator seeded by (seed, epoch, rank); validation sees the data as it is.
    stationary_keep:     share of the training split's stationary samples kept (the ego within
                         STATIONARY_RADIUS of where it stands at t0 over its whole past and future;
                         drawn once per seed). What holds a car still in a log (a red light, a parked
                         wait) is mostly not in the planner's input, so a log that stands for 20 s
                         teaches only "stay where you stand", the copycat shortcut (1 = keep all).
    """

    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    seed: int = 0
    val_fraction: float = 0.2
    num_workers: int = 0
    device: str = "auto"
    dt: float = 0.1
    mirror: float = 0.0
    perturb: float = 0.0
    perturb_offset: float = 1.0
    perturb_yaw: float = 0.1
    recovery_s: float = 3.0
    history_dropout: float = 0.0
    stationary_keep: float = 1.0
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossWeights = field(default_factory=LossWeights)

    def __post_init__(self) -> None:
        for name, low in (("epochs", 1), ("batch_size", 1), ("seed", 0), ("num_workers", 0)):
            int_field(self, name, low)
        for name in ("lr", "dt"):
            float_field(self, name, above=0.0)
        for name in ("weight_decay", "grad_clip"):
            float_field(self, name, low=0.0)
        float_field(self, "val_fraction", low=0.0, below=1.0)
        for name in ("mirror", "perturb", "history_dropout", "stationary_keep"):
            float_field(self, name, low=0.0, high=1.0)
        for name in ("perturb_offset", "perturb_yaw"):
            float_field(self, name, low=0.0)
        float_field(self, "recovery_s", above=0.0)
        choice_field(self, "device", ("auto", "cpu", "cuda"))
        if not isinstance(self.model, ModelConfig):
            raise ValueError(f"TrainConfig.model must be a ModelConfig, got {self.model!r}")
        if not isinstance(self.loss, LossWeights):
            raise ValueError(f"TrainConfig.loss must be a LossWeights, got {self.loss!r}")

    def train_dict(self) -> dict[str, Any]:
        """The [train] table: every field but model and loss."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("model", "loss")}

    def to_dict(self) -> dict[str, Any]:
        """{"model": {...}, "train": {...}, "loss": {...}}, plain types only."""
        return {"model": self.model.to_dict(), "train": self.train_dict(), "loss": asdict(self.loss)}

    @staticmethod
    def from_dict(d: dict[str, Any], where: str = "train config") -> TrainConfig:
        """From `to_dict`'s layout (all tables optional); unknown tables and keys are refused by name."""
        if not isinstance(d, dict):
            raise ValueError(f"{where} must be a table, got {d!r}")
        # A [features] table belongs to the cache (`boxplan data cache --config`): one file may hold both.
        unknown = sorted(set(d) - {"model", "train", "loss", "features"})
        if unknown:
            raise ValueError(f"{where}: unknown table(s) {unknown}; known: ['features', 'loss', 'model', 'train']")
        for table in ("model", "train", "loss"):
            if not isinstance(d.get(table, {}), dict):
                raise ValueError(f"{where} [{table}] must be a table, got {d[table]!r}")
        train = dict(d.get("train", {}))
        known = {f.name for f in fields(TrainConfig)} - {"model", "loss"}
        bad = sorted(set(train) - known)
        if bad:
            raise ValueError(f"{where} [train]: unknown field(s) {bad}; known: {sorted(known)}")
        model = ModelConfig.from_dict(d.get("model", {}), where=f"{where} [model]")
        try:
            loss = LossWeights.from_dict(d.get("loss", {}), where=f"{where} [loss]")
        except ValueError as e:
            raise ValueError(str(e) if where in str(e) else f"{where} [loss]: {e}") from e
        try:
            return TrainConfig(model=model, loss=loss, **train)
        except ValueError as e:
            raise ValueError(f"{where} [train]: {e}") from e

    @staticmethod
    def from_toml(path: str | Path) -> TrainConfig:
        """From a TOML file with tables [model], [train], [loss] (a [features] table, the cache's, is left
        to FeatureConfig.from_toml)."""
        return TrainConfig.from_dict(read_toml(path), where=str(path))


@dataclass
class TrainResult:
    """What a run produced. history: one record per epoch (train loss and parts, val ADE / FDE / loss,
    lr, steps); step_losses: the global-batch loss of every optimiser step of every epoch so far."""

    out_dir: Path
    checkpoint: Path
    history: list[dict[str, Any]]
    step_losses: list[float]
    model: PlannerNet


def split_indices(dataset: Dataset, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) sample indices, sorted, deterministic for a seed.

    With `dataset.sample_keys()` available, whole scenarios (column 0) go to one side.
    """
    n = len(dataset)
    rng = np.random.default_rng([seed, 0x5EED])
    keys = dataset.sample_keys() if hasattr(dataset, "sample_keys") else None
    groups = np.asarray(keys)[:, 0] if keys is not None else np.arange(n)
    unique = np.unique(groups)
    n_val_groups = int(round(val_fraction * len(unique)))
    if val_fraction > 0 and len(unique) > 1:
        n_val_groups = min(max(n_val_groups, 1), len(unique) - 1)
    val_groups = rng.permutation(unique)[:n_val_groups]
    is_val = np.isin(groups, val_groups)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


STATIONARY_RADIUS = 0.5
"""m: a sample whose ego stays this close to its t0 position, past and future, stands still."""


def stationary(dataset: Dataset, indices: np.ndarray, chunk: int = 256) -> np.ndarray:
    """[K] bool: whether each sample's ego stays within STATIONARY_RADIUS of its t0 position over its
    valid past and future (the ego frame's origin)."""
    out = []
    for start in range(0, len(indices), chunk):
        batch = dataset.get_batch(indices[start : start + chunk])
        past = batch.ego_history[..., :2].norm(dim=-1).masked_fill(~batch.ego_history_mask, 0.0)
        future = batch.target[..., :2].norm(dim=-1).masked_fill(~batch.target_mask, 0.0)
        out.append(((past.amax(dim=1) < STATIONARY_RADIUS) & (future.amax(dim=1) < STATIONARY_RADIUS)).numpy())
    return np.concatenate(out) if out else np.zeros(0, dtype=bool)


def thin_stationary(dataset: Dataset, train_idx: np.ndarray, keep: float, seed: int) -> np.ndarray:
    """train_idx with its stationary samples (`stationary`) kept at share `keep`, drawn once per seed."""
    if keep >= 1.0 or len(train_idx) == 0:
        return train_idx
    still = stationary(dataset, train_idx)
    drawn = np.random.default_rng([seed, 0x57A7]).random(len(train_idx)) < keep
    return train_idx[~still | drawn]


def epoch_batches(train_idx: np.ndarray, batch_size: int, seed: int, epoch: int) -> list[np.ndarray]:
    """The global batches of one epoch: a permutation seeded by (seed, epoch), partial batch dropped."""
    order = np.random.default_rng([seed, epoch]).permutation(train_idx)
    steps = len(order) // batch_size
    return [order[i * batch_size : (i + 1) * batch_size] for i in range(steps)]


class _Steps(torch.utils.data.Dataset):
    """Batches by step for a DataLoader: item i is dataset.get_batch(index_lists[i])."""

    def __init__(self, dataset: Dataset, index_lists: list[np.ndarray]):
        self.dataset, self.index_lists = dataset, index_lists

    def __len__(self) -> int:
        return len(self.index_lists)

    def __getitem__(self, i: int) -> Batch:
        return self.dataset.get_batch(self.index_lists[i])


def _identity(x: Batch) -> Batch:
    return x


def iter_batches(dataset: Dataset, index_lists: list[np.ndarray], num_workers: int) -> Iterator[Batch]:
    """Yield get_batch(indices) for each list, in order (in worker processes when num_workers > 0)."""
    if num_workers == 0:
        for idx in index_lists:
            yield dataset.get_batch(idx)
        return
    loader = torch.utils.data.DataLoader(
        _Steps(dataset, index_lists), batch_size=None, shuffle=False, num_workers=num_workers,
        collate_fn=_identity,
    )
    yield from loader


@torch.no_grad()
def displacement_errors(plan: torch.Tensor, target: torch.Tensor, mask: torch.Tensor):
    """Per-sample ADE and FDE (m) over available target steps.

    plan, target [B, T, 3]; mask [B, T] -> ade [B], fde [B] (at each sample's last available step),
    has [B] bool (samples with at least one available step; the others hold 0).
    """
    dist = torch.hypot(plan[..., 0] - target[..., 0], plan[..., 1] - target[..., 1])
    m = mask.to(dist.dtype)
    count = m.sum(dim=1)
    has = count > 0
    ade = (dist * m).sum(dim=1) / count.clamp(min=1.0)
    steps = torch.arange(mask.shape[1], device=mask.device)
    last = torch.where(mask, steps, -1).amax(dim=1)
    fde = torch.where(has, dist.gather(1, last.clamp(min=0)[:, None])[:, 0], torch.zeros_like(ade))
    return ade, fde, has


@torch.no_grad()
def evaluate(
    model: PlannerNet, loss_fn: PlanningLoss, dataset: Dataset, indices: np.ndarray, batch_size: int,
    ctx: DistContext, num_workers: int = 0,
) -> dict[str, float]:
    """Mean val loss, ADE and FDE over `indices`, sharded over ranks (rank r takes indices[r::N])."""
    was_training = model.training
    model.eval()
    mine = indices[ctx.rank :: ctx.world_size]
    lists = [mine[i : i + batch_size] for i in range(0, len(mine), batch_size)]
    sums = torch.zeros(4, dtype=torch.float64, device=ctx.device)  # loss * n, ade, fde, samples with a target
    samples = torch.zeros(1, dtype=torch.float64, device=ctx.device)
    for batch in iter_batches(dataset, lists, num_workers):
        batch = batch.to(ctx.device)
        plan = model(batch)
        out = loss_fn(plan, batch)
        ade, fde, has = displacement_errors(plan, batch.target, batch.target_mask)
        sums += torch.stack([out.total.double() * len(batch), ade.double().sum(), fde.double().sum(),
                             has.double().sum()])
        samples += len(batch)
    all_reduce_sum(sums, ctx)
    all_reduce_sum(samples, ctx)
    model.train(was_training)
    n, k = float(samples), max(float(sums[3]), 1.0)
    if n == 0:
        return {}
    return {"val_loss": float(sums[0]) / n, "val_ade": float(sums[1]) / k, "val_fde": float(sums[2]) / k}


def _check_dataset(dataset: Dataset, config: TrainConfig) -> None:
    """Refuse a feature cache built for another agent representation, horizon or time step."""
    feature_config = getattr(dataset, "config", None)
    sample = getattr(feature_config, "sample", None)
    fa = getattr(feature_config, "agent_features", None)
    if isinstance(fa, int) and fa != config.model.agent_features:
        raise ValueError(
            f"the data set has {fa} agent features ({getattr(feature_config, 'agent_repr', '?')!r}), "
            f"[model] agent_features is {config.model.agent_features} ({config.model.agent_repr!r})"
        )
    fm = getattr(feature_config, "map_features", None)
    if isinstance(fm, int) and fm != config.model.map_features:
        raise ValueError(f"the data set has {fm} map point features (route {fm > 4}), "
                         f"[model] map_features is {config.model.map_features}")
    if isinstance(fm, int) and fm == 4 and config.model.prior == "route":
        raise ValueError("[model] prior 'route' follows Batch.route_path, which a data set without the route "
                         "features holds as straight ahead: build the cache with [features] route = true")
    if config.perturb > 0 and getattr(feature_config, "agent_repr", "bev") != "bev":
        raise ValueError("[train] perturb moves the ego in ego-frame geometry: it needs `bev` agents")
    steps = getattr(sample, "future_steps", None)
    if isinstance(steps, int) and steps != config.model.horizon:
        raise ValueError(f"the data set has {steps} future steps, [model] horizon is {config.model.horizon}")
    dt = getattr(sample, "dt", None)
    if isinstance(dt, float) and abs(dt - config.dt) > 1e-9:
        raise ValueError(f"the data set's step is {dt} s, [train] dt is {config.dt} s")


# Fields a resumed run may change: they do not change what is computed.
RESUME_MAY_DIFFER = frozenset({"train.num_workers", "train.device"})


def _config_differences(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _config_differences(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        a, b = list(a), list(b)
    return [] if a == b else [f"{prefix[:-1]}: checkpoint {a!r}, now {b!r}"]


def _reduce_parts(parts: dict[str, torch.Tensor], ctx: DistContext) -> dict[str, float]:
    """Mean over ranks of each logged loss part (each already a mean over the rank's share)."""
    names = sorted(parts)
    values = torch.stack([parts[k].detach().to(torch.float64) for k in names])
    all_reduce_sum(values, ctx)
    values = values / ctx.world_size
    return dict(zip(names, values.tolist(), strict=True))


def train(
    config: TrainConfig,
    dataset: Dataset,
    out_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    features: dict[str, Any] | None = None,
) -> TrainResult:
    """Train PlannerNet on `dataset`, writing checkpoints to `out_dir`; see the module docstring.

    features: the dataset's feature config (FeatureConfig.to_dict()), stored in every checkpoint under
    "features" so a Planner rebuilds the same inputs from raw observations."""
    ctx = setup_distributed(config.device)
    try:
        return _train(config, dataset, Path(out_dir), resume, progress, ctx, features)
    finally:
        teardown_distributed(ctx)


def _train(
    config: TrainConfig, dataset: Dataset, out: Path, resume: bool, progress: bool, ctx: DistContext,
    features: dict[str, Any] | None = None,
) -> TrainResult:
    _check_dataset(dataset, config)
    if config.batch_size % ctx.world_size:
        raise ValueError(
            f"TrainConfig.batch_size ({config.batch_size}) must be a multiple of the number of processes "
            f"({ctx.world_size}): each takes an equal share of every global batch"
        )
    train_idx, val_idx = split_indices(dataset, config.val_fraction, config.seed)
    train_idx = thin_stationary(dataset, train_idx, config.stationary_keep, config.seed)
    steps_per_epoch = len(train_idx) // config.batch_size
    if steps_per_epoch == 0:
        raise ValueError(
            f"TrainConfig.batch_size ({config.batch_size}) exceeds the {len(train_idx)} training samples"
        )
    torch.manual_seed(config.seed)
    model = PlannerNet(config.model).to(ctx.device)
    loss_fn = PlanningLoss(config.loss, dt=config.dt).to(ctx.device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=config.epochs * steps_per_epoch)
    history: list[dict[str, Any]] = []
    start_epoch = 0
    if resume:
        start_epoch, history = _restore(out / LAST, config, model, optimizer, scheduler, ctx, features,
                                        steps_per_epoch)
    elif ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
    if progress and ctx.is_main:
        tqdm.write(describe(model))
    net: torch.nn.Module = model
    if ctx.distributed:
        net = DistributedDataParallel(model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
    for epoch in range(start_epoch, config.epochs):
        torch.manual_seed(config.seed * 1_000_003 + epoch * 7919 + ctx.rank)  # dropout draws, per rank
        record = _train_epoch(net, model, loss_fn, optimizer, scheduler, dataset, train_idx, epoch, config,
                              ctx, progress)
        record.update(evaluate(model, loss_fn, dataset, val_idx, config.batch_size, ctx, config.num_workers))
        history.append(record)
        if ctx.is_main:
            _write_epoch(out, model, config, optimizer, scheduler, epoch + 1, history, features)
            if progress:
                tqdm.write(epoch_summary(record, config.epochs))
        barrier(ctx)
    steps = [loss for r in history for loss in r["step_losses"]]
    return TrainResult(out_dir=out, checkpoint=out / LAST, history=history, step_losses=steps, model=model)


def epoch_summary(record: dict[str, Any], epochs: int) -> str:
    """One line per epoch: the training loss and its terms, validation ADE / FDE, learning rate."""
    parts = record["train_parts"]
    terms = ", ".join(f"{k} {v:.4g}" for k, v in parts.items() if "/" not in k and k != "total")
    line = f"epoch {record['epoch']}/{epochs}: loss {record['train_loss']:.4g} ({terms})"
    if "val_ade" in record:
        line += f"; val ADE {record['val_ade']:.3f} m, FDE {record['val_fde']:.3f} m"
    return line + f"; lr {record['lr']:.3g}"


def _train_epoch(
    net: torch.nn.Module, model: PlannerNet, loss_fn: PlanningLoss, optimizer: torch.optim.Optimizer,
    scheduler: Any, dataset: Dataset, train_idx: np.ndarray, epoch: int, config: TrainConfig,
    ctx: DistContext, progress: bool,
) -> dict[str, Any]:
    """One pass over the training split -> the epoch's record (mean loss parts, step losses, lr)."""
    net.train()
    batches = [rank_share(g, ctx) for g in epoch_batches(train_idx, config.batch_size, config.seed, epoch)]
    bar = tqdm(
        iter_batches(dataset, batches, config.num_workers), total=len(batches),
        desc=f"epoch {epoch + 1}/{config.epochs}", disable=not (progress and ctx.is_main), leave=False,
    )
    sums: dict[str, float] = {}
    step_losses: list[float] = []
    generator = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch * 7919 + ctx.rank)
    for batch in bar:
        batch = _augment(batch, generator, config).to(ctx.device)
        out = loss_fn(net(batch), batch)
        optimizer.zero_grad(set_to_none=True)
        out.total.backward()
        if config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        scheduler.step()
        parts = _reduce_parts(out.parts, ctx)
        if not math.isfinite(parts["total"]):
            raise FloatingPointError(f"epoch {epoch + 1}: the training loss became {parts['total']}")
        step_losses.append(parts["total"])
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v
        shown = {k: f"{v:.3g}" for k, v in parts.items() if "/" not in k}
        if "imitation/ade" in parts:
            shown["ade"] = f"{parts['imitation/ade']:.3g}"
        bar.set_postfix(shown, refresh=False)
    bar.close()
    means = {k: v / len(batches) for k, v in sums.items()}
    return {
        "epoch": epoch + 1,
        "train_loss": means.get("total", float("nan")),
        "train_parts": means,
        "lr": float(scheduler.get_last_lr()[0]),
        "steps": len(batches),
        "step_losses": step_losses,
    }


def _augment(batch: Batch, generator: torch.Generator, config: TrainConfig) -> Batch:
    if not (config.mirror or config.perturb or config.history_dropout):
        return batch
    return augment(batch, generator, mirror_p=config.mirror, perturb_p=config.perturb,
                   perturb_offset=config.perturb_offset, perturb_yaw=config.perturb_yaw,
                   recovery_s=config.recovery_s, history_dropout=config.history_dropout, dt=config.dt,
                   agent_repr=config.model.agent_repr)


def _write_epoch(
    out: Path, model: PlannerNet, config: TrainConfig, optimizer: torch.optim.Optimizer, scheduler: Any,
    epoch: int, history: list[dict[str, Any]], features: dict[str, Any] | None = None,
) -> None:
    """Checkpoint `epoch_XXXX.pt`, then `last.pt` and `history.json`, each written atomically."""
    metrics = {k: v for k, v in history[-1].items() if isinstance(v, float)}
    for name in (f"epoch_{epoch:04d}.pt", LAST):
        save_checkpoint(out / name, model, _checkpoint_config(config, features), epoch=epoch, metrics=metrics, history=history,
                        optimizer=optimizer, scheduler=scheduler)
    tmp = out / f".{HISTORY}.tmp"
    tmp.write_text(json.dumps(history, indent=2))
    tmp.replace(out / HISTORY)


def _checkpoint_config(config: TrainConfig, features: dict[str, Any] | None) -> dict[str, Any]:
    out = config.to_dict()
    if features is not None:
        out["features"] = features
    return out


def _restore(
    path: Path, config: TrainConfig, model: PlannerNet, optimizer: torch.optim.Optimizer, scheduler: Any,
    ctx: DistContext, features: dict[str, Any] | None = None, steps_per_epoch: int = 0,
) -> tuple[int, list[dict[str, Any]]]:
    """Load `last.pt` into model, optimizer and scheduler -> (epochs done, history).

    Everything is checked before it is loaded, naming the file and field: the config, the epoch against
    the run's epochs and the history, the weights' shapes, and the optimizer's and scheduler's state
    against the ones this run builds (same hyper-parameters, one step per batch so far, finite)."""
    state = read_checkpoint(path, map_location=ctx.device)
    diff = [d for d in _config_differences(state["config"], _checkpoint_config(config, features))
            if d.split(":")[0] not in RESUME_MAY_DIFFER]
    if diff:
        raise CheckpointError(f"{path}: cannot resume with another config: " + "; ".join(diff))
    for key in ("optimizer_state", "scheduler_state", "history"):
        if key not in state:
            raise CheckpointError(f"{path}: not a training checkpoint (no {key}), cannot resume")
    epoch, history = state["epoch"], state["history"]
    if epoch > config.epochs:
        raise CheckpointError(f"{path}: field 'epoch' is {epoch}, but the run has {config.epochs} epochs")
    if len(history) != epoch or not all(isinstance(r, dict) and r.get("epoch") == i + 1 for i, r in enumerate(history)):
        raise CheckpointError(f"{path}: field 'history' must hold one record per epoch done ({epoch}), "
                              f"got {len(history)}")
    check_weight_shapes(model, state["model_state"], path)
    model.load_state_dict(state["model_state"])
    steps = epoch * steps_per_epoch
    _load_optimizer(optimizer, state["optimizer_state"], steps, path)
    _load_scheduler(scheduler, state["scheduler_state"], steps, path)
    return epoch, list(history)


def _load_optimizer(optimizer: torch.optim.Optimizer, saved: dict[str, Any], steps: int, path: Path) -> None:
    """Load the optimizer's state once it matches this run's optimizer: same hyper-parameters (the
    learning rate follows the schedule), moments of the parameters' shapes, `steps` steps, finite."""
    where = f"{path}: optimizer_state"
    check_finite(saved, path, "optimizer_state")
    fresh = optimizer.state_dict()
    groups, moments = saved.get("param_groups"), saved.get("state")
    if not isinstance(groups, list) or not isinstance(moments, dict) or len(groups) != len(fresh["param_groups"]):
        raise CheckpointError(f"{where} must hold 'param_groups' ({len(fresh['param_groups'])}) and 'state'")
    for i, (got, want) in enumerate(zip(groups, fresh["param_groups"])):
        if not isinstance(got, dict) or set(got) != set(want):
            raise CheckpointError(f"{where}.param_groups[{i}] must have the keys {sorted(want)}")
        for key in set(want) - {"lr", "params"}:
            if got[key] != want[key] or type(got[key]) is not type(want[key]):
                raise CheckpointError(f"{where}.param_groups[{i}].{key} is {got[key]!r}, this run has {want[key]!r}")
        if not isinstance(got["lr"], float):
            raise CheckpointError(f"{where}.param_groups[{i}].lr must be a number, got {got['lr']!r}")
    params = [p for g in optimizer.param_groups for p in g["params"]]
    ids = [i for g in groups for i in (g["params"] if isinstance(g["params"], list) else [])]
    if len(ids) != len(params):
        raise CheckpointError(f"{where} lists {len(ids)} parameters, the model has {len(params)}")
    shapes = dict(zip(ids, (p.shape for p in params)))
    for pid, moment in moments.items():
        _check_moment(moment, shapes.get(pid), steps, f"{where}.state[{pid!r}]")
    try:
        optimizer.load_state_dict(saved)
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as e:
        raise CheckpointError(f"{where} does not fit this run's optimizer ({e})") from e


def _check_moment(moment: Any, shape: torch.Size | None, steps: int, where: str) -> None:
    """One parameter's AdamW state: step count `steps`, moments of the parameter's shape."""
    if shape is None or not isinstance(moment, dict) or set(moment) != {"step", "exp_avg", "exp_avg_sq"}:
        raise CheckpointError(f"{where} must be one parameter's AdamW state (step, exp_avg, exp_avg_sq)")
    if not all(isinstance(v, torch.Tensor) for v in moment.values()):
        raise CheckpointError(f"{where}: step, exp_avg and exp_avg_sq must be tensors")
    if moment["step"].numel() != 1 or float(moment["step"]) != steps:
        raise CheckpointError(f"{where}.step is {moment['step'].tolist()}, expected {steps} (one per batch so far)")
    for key in ("exp_avg", "exp_avg_sq"):
        if moment[key].shape != shape:
            raise CheckpointError(f"{where}.{key} has shape {list(moment[key].shape)}, the parameter {list(shape)}")


def _load_scheduler(scheduler: Any, saved: dict[str, Any], steps: int, path: Path) -> None:
    """Load the schedule's state once it matches this run's: same settings, `steps` steps taken."""
    where = f"{path}: scheduler_state"
    check_finite(saved, path, "scheduler_state")
    fresh = scheduler.state_dict()
    if set(saved) != set(fresh):
        raise CheckpointError(f"{where} must have the keys {sorted(fresh)}, got {sorted(saved)}")
    expected = {**fresh, "last_epoch": steps, "_step_count": steps + 1}
    for key in set(fresh) - {"_last_lr"}:
        if saved[key] != expected[key] or type(saved[key]) is not type(expected[key]):
            raise CheckpointError(f"{where}.{key} is {saved[key]!r}, this run expects {expected[key]!r}")
    last = saved["_last_lr"]
    if not isinstance(last, list) or len(last) != len(fresh["_last_lr"]) or not all(isinstance(v, float) for v in last):
        raise CheckpointError(f"{where}._last_lr must be {len(fresh['_last_lr'])} learning rate(s), got {last!r}")
    scheduler.load_state_dict(saved)


__all__ = ["TrainConfig", "TrainResult", "displacement_errors", "evaluate", "split_indices", "train"]
