"""Checkpoints: round trip, weights-only loading, refusal of pickled objects, atomic writes."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import boxplan
from boxplan.model import CheckpointError, PlannerNet, load_checkpoint, random_batch, save_checkpoint
from boxplan.model import checkpoint as ckpt_module
from tests.model.helpers import tiny_config


def _trained_net(**kw) -> PlannerNet:
    """A network whose weights differ from any fresh initialisation."""
    torch.manual_seed(1)
    net = PlannerNet(tiny_config(**kw))
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return net.eval()


@pytest.mark.parametrize("readout", ["sum", "max"])
def test_round_trip_gives_identical_outputs(tmp_path, readout):
    net = _trained_net(readout=readout)
    batch = random_batch(3, agents=4, map_elements=5, history=6, points=5, horizon=20, seed=3)
    path = save_checkpoint(tmp_path / "net.pt", net, epoch=7, metrics={"val_ade": 1.5})
    loaded, config = load_checkpoint(path)
    assert config["model"] == net.config.to_dict()
    assert loaded.config == net.config and not loaded.training
    with torch.no_grad():
        assert torch.equal(net(batch), loaded(batch))


def test_plain_torch_load_with_weights_only(tmp_path):
    net = _trained_net()
    path = save_checkpoint(tmp_path / "net.pt", net, epoch=2, metrics={"val_fde": 3.25})
    state = torch.load(path, weights_only=True)
    assert state["format"] == "boxplan-checkpoint"
    assert state["version"] == boxplan.__version__
    assert state["epoch"] == 2 and state["metrics"] == {"val_fde": 3.25}
    assert state["config"]["model"]["hidden"] == 32
    for k, v in net.state_dict().items():
        assert torch.equal(state["model_state"][k], v)


class _Evil:
    """Unpickling this would run Path.touch on the flag file."""

    def __init__(self, flag: Path):
        self.flag = flag

    def __reduce__(self):
        return (Path.touch, (self.flag,))


def test_checkpoint_with_a_pickled_object_is_refused(tmp_path):
    net = _trained_net()
    good = save_checkpoint(tmp_path / "good.pt", net)
    state = torch.load(good, weights_only=True)
    flag = tmp_path / "code-ran"
    state["config"]["extra"] = _Evil(flag)
    torch.save(state, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(tmp_path / "evil.pt")
    assert not flag.exists()


def test_save_refuses_non_plain_config_values(tmp_path):
    net = _trained_net()
    config = {"model": net.config.to_dict(), "train": {"when": object()}}
    with pytest.raises(TypeError, match=r"config\.train\.when"):
        save_checkpoint(tmp_path / "x.pt", net, config)
    assert not any(tmp_path.iterdir())


def test_save_refuses_a_config_that_does_not_describe_the_model(tmp_path):
    net = _trained_net()
    with pytest.raises(ValueError, match="does not describe"):
        save_checkpoint(tmp_path / "x.pt", net, tiny_config(hidden=64))


def test_bad_files_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a boxplan checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a zip file at all")
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "junk.pt")


def test_weights_that_do_not_fit_the_config_are_refused(tmp_path):
    net = _trained_net()
    path = save_checkpoint(tmp_path / "net.pt", net)
    state = torch.load(path, weights_only=True)
    state["config"]["model"]["hidden"] = 64
    torch.save(state, path)
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(path)


def test_write_is_atomic(tmp_path, monkeypatch):
    """A save that fails half way leaves the previous checkpoint intact and no temporary file."""
    net = _trained_net()
    path = save_checkpoint(tmp_path / "net.pt", net, epoch=1)
    before = path.read_bytes()

    def broken_save(obj, f):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(ckpt_module.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, net, epoch=2)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["net.pt"]


def test_other_version_warns(tmp_path):
    net = _trained_net()
    path = save_checkpoint(tmp_path / "net.pt", net)
    state = torch.load(path, weights_only=True)
    state["version"] = "0.0.1"
    torch.save(state, path)
    with pytest.warns(UserWarning, match="0.0.1"):
        load_checkpoint(path)


DATA = Path(__file__).parent / "data"


def test_a_checkpoint_from_before_aggregate_rebuilds_the_network_it_was_trained_as():
    """tests/model/data/before_aggregate.pt was written by boxplan before ModelConfig.aggregate, when
    each pooling layer pooled with `readout` (sum); its plan on a fixed batch was stored beside it."""
    net, config = load_checkpoint(DATA / "before_aggregate.pt")
    assert "aggregate" not in torch.load(DATA / "before_aggregate.pt", weights_only=True)["config"]["model"]
    assert net.config.readout == net.config.aggregate == "sum" and config["model"]["aggregate"] == "sum"
    batch = random_batch(2, agents=3, map_elements=4, history=5, points=4, horizon=10, seed=11)
    want = torch.load(DATA / "before_aggregate_plan.pt", weights_only=True)["plan"]
    with torch.no_grad():
        torch.testing.assert_close(net(batch), want, rtol=1e-5, atol=1e-4)
        default = PlannerNet(ckpt_module.ModelConfig.from_dict({**config["model"], "aggregate": "max"}))
        default.load_state_dict(net.state_dict())
        assert (default.eval()(batch) - want).abs().max() > 1e-2  # today's default is another network


@pytest.mark.parametrize("readout", ["sum", "max", "mean"])
def test_a_stored_config_without_aggregate_pools_with_its_readout(tmp_path, readout):
    net = _trained_net(readout=readout, aggregate=readout)
    path = save_checkpoint(tmp_path / "net.pt", net)
    state = torch.load(path, weights_only=True)
    del state["config"]["model"]["aggregate"]
    torch.save(state, path)
    loaded, _ = load_checkpoint(path)
    assert loaded.config == net.config
    new = {k: v for k, v in tiny_config(readout=readout).to_dict().items() if k != "aggregate"}
    assert ckpt_module.ModelConfig.from_dict(new).aggregate == "max"  # a config file: today's default
    batch = random_batch(3, agents=4, map_elements=5, history=6, points=5, horizon=20, seed=3)
    with torch.no_grad():
        assert torch.equal(net(batch), loaded(batch))


def test_a_new_checkpoint_keeps_its_aggregate(tmp_path):
    net = _trained_net(readout="sum", aggregate="mean")
    loaded, config = load_checkpoint(save_checkpoint(tmp_path / "net.pt", net))
    assert loaded.config.aggregate == config["model"]["aggregate"] == "mean"
