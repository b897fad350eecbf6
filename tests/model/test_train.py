"""Training: TOML config, determinism, checkpoints per epoch, resume, data loading, DDP parity."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from boxplan.losses import LossWeights
from boxplan.model import BatchDataset, CheckpointError, TrainConfig, load_checkpoint, random_batch, train
from boxplan.model.train import displacement_errors, epoch_batches, split_indices, stationary, thin_stationary
from tests.model.helpers import tiny_config, training_case

REPO = Path(__file__).resolve().parents[2]


def _params(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


TOML = """
[model]
hidden = 64
readout = "max"
horizon = 20

[train]
epochs = 3
batch_size = 8
lr = 0.002
seed = 11

[loss]
imitation = 1.0
jerk = 0.1
"""


def test_toml_config(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text(TOML)
    cfg = TrainConfig.from_toml(path)
    assert cfg.model == replace(tiny_config(hidden=64, readout="max"), context=128, heads=8, agent_repr="image_boxes", agent_features=5)
    assert (cfg.epochs, cfg.batch_size, cfg.lr, cfg.seed) == (3, 8, 0.002, 11)
    assert cfg.loss == LossWeights(imitation=1.0, jerk=0.1)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize(
    ("edit", "name"),
    [
        (("[train]", "[train]\nlearning_rate = 0.1"), "learning_rate"),
        (("[model]", "[model]\nwidth = 3"), "width"),
        (("[loss]", "[loss]\nsmoothness = 2.0"), "smoothness"),
        (("[loss]", "[optim]\nfoo = 1\n[loss]"), "optim"),
    ],
)
def test_toml_unknown_keys_are_refused_by_name(tmp_path, edit, name):
    path = tmp_path / "run.toml"
    path.write_text(TOML.replace(*edit))
    with pytest.raises(ValueError, match=name):
        TrainConfig.from_toml(path)


def test_train_config_validation():
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="val_fraction"):
        TrainConfig(val_fraction=1.0)
    with pytest.raises(ValueError, match="device"):
        TrainConfig(device="tpu")


def test_split_is_disjoint_deterministic_and_by_scenario():
    data = BatchDataset(random_batch(20, agents=2, map_elements=2, history=3, points=3, horizon=5))
    tr, va = split_indices(data, 0.25, seed=4)
    assert len(va) == 5 and len(tr) == 15
    assert np.array_equal(np.sort(np.concatenate([tr, va])), np.arange(20))
    tr2, va2 = split_indices(data, 0.25, seed=4)
    assert np.array_equal(va, va2) and np.array_equal(tr, tr2)
    assert not np.array_equal(split_indices(data, 0.25, seed=5)[1], va)

    class Keyed(BatchDataset):
        def sample_keys(self) -> np.ndarray:  # 5 scenarios of 4 windows each
            return np.stack([np.arange(20) // 4, np.arange(20) % 4], axis=-1)

    tr, va = split_indices(Keyed(data.batch), 0.4, seed=0)
    assert len(va) == 8
    assert set(va // 4).isdisjoint(set(tr // 4))


def test_epoch_batches_permute_and_drop_the_partial_batch():
    idx = np.arange(10, 21)
    batches = epoch_batches(idx, 4, seed=0, epoch=0)
    assert [len(b) for b in batches] == [4, 4]
    assert len(np.unique(np.concatenate(batches))) == 8 and set(np.concatenate(batches)) <= set(idx)
    assert not np.array_equal(np.concatenate(batches), np.concatenate(epoch_batches(idx, 4, 0, 1)))


def test_displacement_errors_known_answer():
    plan = torch.zeros(2, 3, 3)
    target = torch.zeros(2, 3, 3)
    target[0, :, 0] = torch.tensor([3.0, 0.0, 0.0])
    target[0, :, 1] = torch.tensor([4.0, 1.0, 2.0])
    mask = torch.tensor([[True, True, False], [False, False, False]])
    ade, fde, has = displacement_errors(plan, target, mask)
    torch.testing.assert_close(ade, torch.tensor([3.0, 0.0]))  # (5 + 1) / 2
    torch.testing.assert_close(fde, torch.tensor([1.0, 0.0]))  # the last available step
    assert has.tolist() == [True, False]


def test_training_is_deterministic_and_learns(tmp_path):
    config, data = training_case(epochs=4)  # max-pooling layers learn this case more slowly than sums
    a = train(config, data, tmp_path / "a", progress=False)
    b = train(config, data, tmp_path / "b", progress=False)
    assert len(a.step_losses) == 4 * 4  # 18 training samples -> 4 steps of 4 per epoch
    assert a.step_losses == b.step_losses
    assert all(torch.equal(x, y) for x, y in zip(_params(a.model).values(), _params(b.model).values(),
                                                   strict=True))
    assert a.history[-1]["train_loss"] < 0.8 * a.history[0]["step_losses"][0]
    assert a.history[-1]["val_ade"] < a.history[0]["val_ade"]
    for rec in a.history:
        assert {"val_ade", "val_fde", "val_loss", "lr", "train_parts"} <= set(rec)
        assert rec["val_fde"] >= 0 and rec["val_ade"] >= 0
    assert a.history[-1]["lr"] == pytest.approx(0.0, abs=1e-12)  # the cosine ends at 0


def test_checkpoint_per_epoch_and_history(tmp_path):
    config, data = training_case(epochs=2)
    result = train(config, data, tmp_path, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["epoch_0001.pt", "epoch_0002.pt", "history.json",
                                                        "last.pt"]
    assert json.loads((tmp_path / "history.json").read_text()) == result.history
    model, cfg = load_checkpoint(tmp_path / "last.pt")
    assert TrainConfig.from_dict(cfg) == config
    state = torch.load(tmp_path / "epoch_0001.pt", weights_only=True)
    assert state["epoch"] == 1 and set(state["metrics"]) >= {"val_ade", "val_fde", "train_loss"}
    assert {"optimizer_state", "scheduler_state"} <= set(state)
    batch = data.get_batch(np.arange(3))
    result.model.eval()
    with torch.no_grad():
        assert torch.equal(model(batch), result.model(batch))


def test_resume_continues_from_the_saved_epoch(tmp_path):
    config, data = training_case(epochs=3)
    full = train(config, data, tmp_path / "full", progress=False)
    part = tmp_path / "part"
    part.mkdir()
    shutil.copy(tmp_path / "full" / "epoch_0001.pt", part / "last.pt")
    resumed = train(config, data, part, resume=True, progress=False)
    assert resumed.history == full.history
    assert resumed.step_losses == full.step_losses
    assert all(torch.equal(x, y) for x, y in zip(_params(full.model).values(), _params(resumed.model).values(),
                                                   strict=True))
    assert not (part / "epoch_0001.pt").exists() and (part / "epoch_0003.pt").exists()


def test_resume_refuses_another_config_or_no_checkpoint(tmp_path):
    config, data = training_case(epochs=1)
    train(config, data, tmp_path, progress=False)
    with pytest.raises(CheckpointError, match="train.lr"):
        train(replace(config, lr=0.1), data, tmp_path, resume=True, progress=False)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        train(config, data, tmp_path / "empty", resume=True, progress=False)


def test_batch_size_larger_than_the_split_is_refused(tmp_path):
    config, data = training_case(batch_size=32)
    with pytest.raises(ValueError, match="batch_size"):
        train(config, data, tmp_path, progress=False)


def test_worker_processes_give_the_same_run(tmp_path):
    config, data = training_case(epochs=1)
    a = train(config, data, tmp_path / "a", progress=False)
    b = train(replace(config, num_workers=1), data, tmp_path / "b", progress=False)
    assert a.step_losses == b.step_losses


def test_progress_bar_shows_the_parameter_count_and_loss_parts(tmp_path, capsys):
    config, data = training_case(epochs=1, loss=LossWeights(imitation=1.0, jerk=1e-4))
    train(config, data, tmp_path, progress=True)
    err = capsys.readouterr()
    text = err.out + err.err
    assert "trainable parameters" in text
    assert "imitation" in text and "jerk" in text


@pytest.mark.slow
def test_two_process_ddp_matches_one_process(tmp_path):
    """torchrun with 2 CPU processes (gloo), 2 samples each, against one process on batches of 4."""
    config, data = training_case()
    single = train(config, data, tmp_path / "single", progress=False)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(Path(__file__).with_name("ddp_worker.py")), str(tmp_path / "ddp")]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    history = json.loads((tmp_path / "ddp" / "history.json").read_text())
    ddp_losses = [x for rec in history for x in rec["step_losses"]]
    np.testing.assert_allclose(ddp_losses, single.step_losses, rtol=1e-5, atol=1e-5)
    model, _ = load_checkpoint(tmp_path / "ddp" / "last.pt")
    for (name, p), q in zip(model.state_dict().items(), single.model.state_dict().values(), strict=True):
        torch.testing.assert_close(p, q.cpu(), atol=1e-5, rtol=0, msg=name)
    np.testing.assert_allclose(history[-1]["val_ade"], single.history[-1]["val_ade"], rtol=1e-5)


def test_resume_may_change_workers(tmp_path):
    config, data = training_case(epochs=2)
    full = train(config, data, tmp_path / "full", progress=False)
    part = tmp_path / "part"
    part.mkdir()
    shutil.copy(tmp_path / "full" / "epoch_0001.pt", part / "last.pt")
    resumed = train(replace(config, num_workers=1), data, part, resume=True, progress=False)
    assert resumed.step_losses == full.step_losses


def test_a_run_written_before_stationary_keep_resumes(tmp_path):
    from boxplan.model.checkpoint import read_checkpoint

    config, data = training_case(epochs=2)
    full = train(config, data, tmp_path / "full", progress=False)
    state = read_checkpoint(tmp_path / "full" / "epoch_0001.pt")
    del state["config"]["train"]["stationary_keep"]  # as checkpoints from before the field hold it
    part = tmp_path / "part"
    part.mkdir()
    torch.save(state, part / "last.pt")
    assert train(config, data, part, resume=True, progress=False).step_losses == full.step_losses
    with pytest.raises(CheckpointError, match="train.stationary_keep"):
        train(replace(config, stationary_keep=0.5), data, part, resume=True, progress=False)


def test_a_feature_cache_for_another_model_is_refused(tmp_path):
    from boxplan.scene.features import FeatureConfig
    from boxplan.scene.samples import SampleConfig

    config, data = training_case()

    class Cache(BatchDataset):
        def __init__(self, batch, feature_config):
            super().__init__(batch)
            self.config = feature_config

    with pytest.raises(ValueError, match="agent features"):
        train(config, Cache(data.batch, FeatureConfig(agent_repr="image_boxes")), tmp_path, progress=False)
    with pytest.raises(ValueError, match="horizon"):
        train(config, Cache(data.batch, FeatureConfig(agent_repr="bev")), tmp_path, progress=False)
    with pytest.raises(ValueError, match="dt"):
        train(config, Cache(data.batch, FeatureConfig(SampleConfig(future_steps=20, dt=0.2), agent_repr="bev")), tmp_path,
              progress=False)


def test_rank_shares_are_equal_contiguous_slices():
    from boxplan.model.distributed import DistContext, rank_share

    g = np.arange(10, 18)
    shares = [rank_share(g, DistContext(rank=r, world_size=4)) for r in range(4)]
    assert [s.tolist() for s in shares] == [[10, 11], [12, 13], [14, 15], [16, 17]]
    with pytest.raises(ValueError, match="equally"):
        rank_share(np.arange(6), DistContext(rank=0, world_size=4))


def test_mean_of_share_gradients_is_the_global_batch_gradient():
    """What DDP relies on: averaging the gradients of per-share mean losses over equal shares gives the
    gradient of the global-batch mean loss (here without processes: two shares in one process)."""
    from boxplan.losses import PlanningLoss
    from boxplan.model import PlannerNet

    config, data = training_case()
    torch.manual_seed(0)
    net = PlannerNet(config.model)
    torch.nn.init.normal_(net.head[-1].weight, std=0.1)
    loss_fn = PlanningLoss(config.loss)

    def grads(idx):
        net.zero_grad()
        batch = data.get_batch(idx)
        loss_fn(net(batch), batch).total.backward()
        return [p.grad.clone() for p in net.parameters()]

    whole = grads(np.arange(8))
    halves = [grads(np.arange(4)), grads(np.arange(4, 8))]
    for g, a, b in zip(whole, *halves, strict=True):
        torch.testing.assert_close(g, (a + b) / 2, atol=1e-6, rtol=1e-4)


def _standing(batch, rows):
    """The samples at `rows` made to stand: the ego at its t0 position over its past and future."""
    history, target = batch.ego_history.clone(), batch.target.clone()
    history[rows, :, :2] = 0.0
    history[rows, :, 4:6] = 0.0
    target[rows, :, :2] = 0.0
    return replace(batch, ego_history=history, target=target)


def test_stationary_finds_the_samples_whose_ego_never_moves():
    batch = random_batch(batch_size=6, horizon=20, seed=3)
    batch = _standing(batch, [1, 4])
    # Sample 2 creeps 0.4 m over its future: still standing by the 0.5 m radius. Sample 5 moves 0.6 m.
    batch = _standing(batch, [2, 5])
    batch.target[2, -1, 0] = 0.4
    batch.target[5, -1, 0] = 0.6
    got = stationary(BatchDataset(batch), np.arange(6), chunk=4)
    assert got.tolist() == [False, True, True, False, True, False]


def test_thinning_keeps_every_moving_sample_and_the_share_of_standing_ones():
    batch = _standing(random_batch(batch_size=200, agents=2, map_elements=2, horizon=10, seed=1), list(range(100)))
    data, idx = BatchDataset(batch), np.arange(200)
    assert thin_stationary(data, idx, 1.0, seed=0) is idx
    kept = thin_stationary(data, idx, 0.25, seed=0)
    assert set(range(100, 200)) <= set(kept.tolist())
    assert 10 <= int((kept < 100).sum()) <= 45  # about 25 of the 100 standing ones
    assert np.array_equal(kept, thin_stationary(data, idx, 0.25, seed=0))  # one draw per seed
    assert int((thin_stationary(data, idx, 0.0, seed=0) < 100).sum()) == 0
