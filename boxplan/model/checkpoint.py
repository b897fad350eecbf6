"""Checkpoints: written atomically, read with torch.load(weights_only=True) only.

A checkpoint is a dict of tensors and plain containers (dict, list, tuple, str, int, float, bool, None):

    format        "boxplan-checkpoint"      format_version  1
    version       boxplan.__version__ that wrote it
    config        {"model": ModelConfig.to_dict(), and for training runs "train": {...}, "loss": {...}}
    model_state   the network's state_dict
    epoch         epochs completed (0 for a bare model)
    metrics       {name: float} of the last epoch
    history       [{...}, ...] one record per epoch (training runs)
    optimizer_state, scheduler_state   present for training runs (resume)

Nothing in it is unpickled as an arbitrary object, so loading a checkpoint from elsewhere cannot run
code; a file that holds anything else is refused. Reading also checks the archive's CRC-32s (torch.load
does not, so a changed byte would load as other weights), each field's kind, that the weights are
finite, and, before any network is built, the model config against the stored shapes on a weightless
(meta) copy: a damaged or crafted file is a CheckpointError naming the file and field.

Older configs are read as the network they were trained as: a model config without `aggregate`
(written before that field, when a pooling GNN layer's aggregate was its `readout`) is read with
aggregate = readout, where ModelConfig's default would be another network with the same weights; a
[train] table without a field added since (TRAIN_FIELDS_ADDED) gets the value those runs trained with.
"""

from __future__ import annotations

import math
import os
import pickle
import tempfile
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch

import boxplan
from boxplan.model.config import ModelConfig
from boxplan.model.network import PlannerNet

FORMAT = "boxplan-checkpoint"
FORMAT_VERSION = 1
REQUIRED_KEYS = ("format", "format_version", "version", "config", "model_state", "epoch")
_PLAIN = (str, int, float, bool, type(None))


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, refused (not weights-only) or does not fit the model."""


def _check_plain(value: Any, where: str) -> None:
    """Raise TypeError naming the key when `value` holds anything weights_only loading would refuse."""
    if isinstance(value, _PLAIN) or isinstance(value, torch.Tensor):
        return
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{where}: key {k!r} must be a str or int")
            _check_plain(v, f"{where}.{k}")
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
        return
    raise TypeError(f"{where}: {type(value).__name__} is not a plain type (str, int, float, bool, None, tensor, "
                    "dict, list, tuple); checkpoints are loaded with weights_only=True")


def config_dict(config: Any, model: PlannerNet) -> dict[str, Any]:
    """The checkpoint's `config`: from a TrainConfig or ModelConfig (anything with to_dict) or a dict;
    None takes the model's own config. Its "model" entry must describe `model`."""
    if config is None:
        config = model.config
    if isinstance(config, ModelConfig):
        out: dict[str, Any] = {"model": config.to_dict()}
    elif hasattr(config, "to_dict"):
        out = dict(config.to_dict())
    elif isinstance(config, dict):
        out = dict(config)
    else:
        raise TypeError(f"config must be a ModelConfig, TrainConfig, dict or None, got {type(config).__name__}")
    out.setdefault("model", model.config.to_dict())
    if ModelConfig.from_dict(out["model"]) != model.config:
        raise ValueError("config['model'] does not describe the model being saved")
    return out


def write_atomic(path: Path, obj: Any) -> None:
    """torch.save `obj` to a temporary file beside `path`, flush it to disk, then os.replace."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(
    path: str | Path,
    model: PlannerNet,
    config: Any = None,
    *,
    epoch: int = 0,
    metrics: dict[str, float] | None = None,
    history: list[dict[str, Any]] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
) -> Path:
    """Write a checkpoint of `model` (and, for training runs, its optimizer and scheduler) atomically.

    config: TrainConfig, ModelConfig, a dict with at least "model", or None (the model's config).
    Raises TypeError naming the field when anything in it is not a plain type.
    """
    model = getattr(model, "module", model)  # unwrap DistributedDataParallel
    state: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "version": boxplan.__version__,
        "config": config_dict(config, model),
        "model_state": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "epoch": int(epoch),
        "metrics": {k: float(v) for k, v in (metrics or {}).items()},
        "history": list(history or []),
    }
    if optimizer is not None:
        state["optimizer_state"] = optimizer.state_dict()
    if scheduler is not None:
        state["scheduler_state"] = scheduler.state_dict()
    for key in ("config", "metrics", "history", "optimizer_state", "scheduler_state"):
        if key in state:
            _check_plain(state[key], key)
    path = Path(path)
    write_atomic(path, state)
    return path


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint dict, loaded with weights_only=True; CheckpointError naming the file and field
    when it is refused, unreadable, or holds a field of the wrong kind or non-finite weights."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    _check_archive(path)
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        if "Weights only load failed" not in str(e):
            raise CheckpointError(f"{path}: unreadable checkpoint (corrupt data: {_first_line(e)})") from e
        raise CheckpointError(
            f"{path}: refused: it holds objects other than tensors and plain containers "
            f"(checkpoints are loaded with weights_only=True): {_first_line(e)}"
        ) from e
    except Exception as e:  # a damaged archive fails in many ways (zip, struct, storage, decoding)
        raise CheckpointError(f"{path}: unreadable checkpoint ({type(e).__name__}: {_first_line(e)})") from e
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a boxplan checkpoint (no format={FORMAT!r})")
    missing = [k for k in REQUIRED_KEYS if k not in state]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {missing}")
    if state["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format_version {state['format_version']!r}, expected {FORMAT_VERSION}")
    _check_fields(state, path)
    state["config"] = upgrade_config(state["config"])
    if state["version"] != boxplan.__version__:
        warnings.warn(
            f"{path}: written by boxplan {state['version']}, loading with {boxplan.__version__}", stacklevel=2
        )
    return state


def _check_archive(path: Path) -> None:
    """A torch checkpoint is a zip archive; torch.load does not check its members' CRC-32s, so a
    changed byte in the weights would load as other weights. Check every member here first."""
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path}: not a checkpoint (not a torch zip archive: truncated, or another kind of file)")
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except Exception as e:  # damaged headers fail in many ways (zipfile, zlib, struct, EOF)
        raise CheckpointError(f"{path}: damaged checkpoint archive ({type(e).__name__}: {_first_line(e)})") from e
    if bad is not None:
        raise CheckpointError(f"{path}: damaged checkpoint: archive member {bad!r} fails its CRC-32 check")


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


# The kind of each field (beyond REQUIRED_KEYS' presence); optional fields are checked when present.
_FIELD_KINDS = {"version": str, "config": dict, "model_state": dict, "metrics": dict, "history": list,
                "optimizer_state": dict, "scheduler_state": dict}


def _check_fields(state: dict[str, Any], path: Path) -> None:
    for key, kind in _FIELD_KINDS.items():
        if key in state and not isinstance(state[key], kind):
            raise CheckpointError(f"{path}: field {key!r} must be a {kind.__name__}, got {type(state[key]).__name__}")
    epoch = state["epoch"]
    if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0:
        raise CheckpointError(f"{path}: field 'epoch' must be an integer >= 0, got {epoch!r}")
    if not isinstance(state["config"].get("model"), dict):
        raise CheckpointError(f"{path}: field 'config' has no 'model' table")
    for key, value in state["model_state"].items():
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"{path}: model_state[{key!r}] must be a tensor, got {type(value).__name__}")
    check_finite(state["model_state"], path, "model_state")


def check_finite(tensors: Any, path: Path, where: str) -> None:
    """Refuse NaN or infinite values anywhere in nested dicts / lists of tensors and numbers."""
    if isinstance(tensors, torch.Tensor):
        if tensors.is_floating_point() and not bool(torch.isfinite(tensors).all()):
            raise CheckpointError(f"{path}: {where} holds NaN or infinite values")
    elif isinstance(tensors, float):
        if not math.isfinite(tensors):
            raise CheckpointError(f"{path}: {where} is {tensors}")
    elif isinstance(tensors, dict):
        for k, v in tensors.items():
            check_finite(v, path, f"{where}[{k!r}]")
    elif isinstance(tensors, (list, tuple)):
        for i, v in enumerate(tensors):
            check_finite(v, path, f"{where}[{i}]")


def check_weight_shapes(model: torch.nn.Module, weights: dict[str, torch.Tensor], path: Path) -> None:
    """The stored tensors must be exactly the model's: same names, same shapes."""
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in weights.items()}
    missing, extra = sorted(set(expected) - set(got)), sorted(set(got) - set(expected))
    wrong = [f"{k}: stored {list(got[k])}, the config gives {list(expected[k])}"
             for k in sorted(set(expected) & set(got)) if got[k] != expected[k]]
    if missing or extra or wrong:
        parts = ([f"missing {missing[:5]}"] if missing else []) + ([f"unexpected {extra[:5]}"] if extra else [])
        raise CheckpointError(f"{path}: weights do not fit the model config: " + "; ".join(parts + wrong[:5]))


TRAIN_FIELDS_ADDED = {"stationary_keep": 1.0}
"""[train] fields added after checkpoints were written, with the value that gives those runs' behaviour."""


def upgrade_config(config: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's config as today's fields read it: the model's (`upgrade_model_config`) and, where
    it has a [train] table, the train fields added since (TRAIN_FIELDS_ADDED) at their old behaviour."""
    out = {**config, "model": upgrade_model_config(config["model"])}
    if isinstance(config.get("train"), dict):
        out["train"] = {**TRAIN_FIELDS_ADDED, **config["train"]}
    return out


def upgrade_model_config(model: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's model config as today's fields read it: without `aggregate` (checkpoints from
    before the field) each pooling layer pooled with `readout`, so aggregate = readout."""
    if "aggregate" in model:
        return model
    return {**model, "aggregate": model.get("readout", ModelConfig().readout)}


def model_config(config: dict[str, Any], path: Path) -> ModelConfig:
    try:
        return ModelConfig.from_dict(config["model"], where=f"{path} config.model")
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad model config in checkpoint ({e})") from e


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[PlannerNet, dict[str, Any]]:
    """Rebuild the network a checkpoint describes, with its weights, in eval mode.

    Returns (model, config dict) where config["model"] is the ModelConfig as a dict (and, for training
    runs, "train" and "loss" the rest of the TrainConfig; "features" the FeatureConfig it was trained on).
    The config is checked against the stored shapes on a weightless (meta) model first, so a crafted
    config never builds a network the stored weights cannot fill.
    """
    path = Path(path)
    state = read_checkpoint(path, map_location)
    config = state["config"]
    model_cfg = model_config(config, path)
    if "features" in config:
        from boxplan.scene.features import FeatureConfig

        try:
            FeatureConfig.from_dict(config["features"], where=f"{path} config.features")
        except ValueError as e:
            raise CheckpointError(str(e)) from e
    with torch.device("meta"):
        check_weight_shapes(PlannerNet(model_cfg), state["model_state"], path)
    model = PlannerNet(model_cfg)
    try:
        model.load_state_dict(state["model_state"])
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the model config ({e})") from e
    model.to(map_location).eval()
    return model, config
