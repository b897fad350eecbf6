"""PlannerNet: masks (bit-for-bit), readouts, input scales, type embedding, bad input, overfitting."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from boxplan.losses import LossWeights, PlanningLoss
from boxplan.model import ModelConfig, PlannerNet, count_parameters, describe, random_batch
from boxplan.model.config import PIXEL_SCALE, POSITION_SCALE, SIZE_SCALE, SPEED_SCALE
from boxplan.model.network import PointEncoder, block_inputs, pool_points, sinusoidal_embedding
from boxplan.scene.batch import Batch
from boxplan.scene.features import FeatureConfig
from tests.model.helpers import pad_with_garbage, tiny_config


def _batch(agent_repr: str = "bev", seed: int = 0, **kw) -> Batch:
    b = random_batch(batch_size=3, agents=5, map_elements=6, history=9, points=7, horizon=20,
                     agent_repr=agent_repr, seed=seed, **kw)
    # Some invalid ego steps too (zeroed, as the feature builder leaves them).
    b.ego_history_mask[0, :2] = False
    b.ego_history[0, :2] = 0.0
    return b


def _net(**kw) -> PlannerNet:
    torch.manual_seed(0)
    net = PlannerNet(tiny_config(**kw)).eval()
    # Non-zero head output weights, so every input path reaches the plan (they start at zero).
    torch.nn.init.normal_(net.head[-1].weight, std=0.1)
    return net


@pytest.mark.parametrize("readout", ["sum", "max", "mean"])
@pytest.mark.parametrize("agent_repr", ["bev", "image_boxes"])
@pytest.mark.parametrize("garbage", [1e30, -3e7, float("nan")])
def test_padding_leaves_output_bit_for_bit_unchanged(readout, agent_repr, garbage):
    fa = 5 if agent_repr == "image_boxes" else 20
    net = _net(readout=readout, agent_repr=agent_repr, agent_features=fa)
    batch = _batch(agent_repr)
    padded = pad_with_garbage(batch, value=garbage)
    assert padded.agents.shape[1] == batch.agents.shape[1] + 3
    assert padded.map_points.shape[2] == batch.map_points.shape[2] + 4
    with torch.no_grad():
        a, b = net(batch), net(padded)
    assert torch.isfinite(a).all()
    assert torch.equal(a, b)


def test_padding_invariance_in_training_mode_gradients():
    """The loss gradients do not see padding either (the network is the same function)."""
    net = _net()
    net.train()
    batch = _batch()
    padded = pad_with_garbage(batch)
    grads = []
    for b in (batch, padded):
        net.zero_grad()
        net(b).square().sum().backward()
        grads.append([p.grad.clone() for p in net.parameters()])
    assert all(torch.equal(g1, g2) for g1, g2 in zip(*grads, strict=True))


def test_all_invalid_agents_equal_no_agents():
    net = _net()
    batch = _batch()
    batch.agents_mask[:] = False
    empty = Batch(**{
        **{f: getattr(batch, f) for f in batch.__dataclass_fields__},
        "agents": batch.agents[:, :0], "agents_mask": batch.agents_mask[:, :0],
        "agents_type": batch.agents_type[:, :0], "agents_future": batch.agents_future[:, :0],
        "agents_future_mask": batch.agents_future_mask[:, :0],
    })
    with torch.no_grad():
        assert torch.equal(net(batch), net(empty))


def test_valid_inputs_do_change_the_plan():
    """Masks do not hide valid content: moving a valid agent, changing a valid element's type or the
    ego's motion each changes the plan of that sample only."""
    net = _net()
    batch = _batch()
    with torch.no_grad():
        base = net(batch)
        for edit in ("agent_xy", "map_type", "ego_speed"):
            b = pad_with_garbage(batch, value=0.0)  # a copy
            if edit == "agent_xy":
                b.agents[1, 1, 8, 0] += 3.0  # agent 0 of sample 1 at t0 (index 1 after the insert)
            elif edit == "map_type":
                b.map_type[1, 1] = (b.map_type[1, 1] + 1) % 9
            else:
                b.ego_history[1, :, 4] *= 1.5
            out = net(b)
            assert not torch.equal(out[1], base[1]), edit
            assert torch.equal(out[0], base[0]) and torch.equal(out[2], base[2]), edit


def test_element_order_does_not_matter():
    """Agents and map elements are sets: permuting them changes only float rounding."""
    net = _net()
    batch = _batch()
    perm_a = torch.tensor([4, 2, 0, 3, 1])
    perm_m = torch.tensor([5, 0, 3, 1, 4, 2])
    permuted = Batch(**{
        **{f: getattr(batch, f) for f in batch.__dataclass_fields__},
        **{f: getattr(batch, f)[:, perm_a] for f in
           ("agents", "agents_mask", "agents_type", "agents_future", "agents_future_mask")},
        **{f: getattr(batch, f)[:, perm_m] for f in ("map_points", "map_mask", "map_type")},
    })
    with torch.no_grad():
        torch.testing.assert_close(net(batch), net(permuted), atol=1e-5, rtol=1e-5)


def test_ego_without_valid_history_is_finite():
    net = _net()
    batch = _batch()
    batch.ego_history_mask[1] = False
    with torch.no_grad():
        assert torch.isfinite(net(batch)).all()


def test_pool_points_known_answers():
    h = torch.tensor([[[[1.0, 2.0], [3.0, 0.0], [5.0, 7.0]], [[4.0, 4.0], [9.0, 9.0], [0.5, 0.5]]]])
    mask = torch.tensor([[[True, True, False], [False, False, False]]])
    assert torch.equal(pool_points(h, mask, "sum"), torch.tensor([[[4.0, 2.0], [0.0, 0.0]]]))
    assert torch.equal(pool_points(h, mask, "mean"), torch.tensor([[[2.0, 1.0], [0.0, 0.0]]]))
    assert torch.equal(pool_points(h, mask, "max"), torch.tensor([[[3.0, 2.0], [0.0, 0.0]]]))


def test_sinusoidal_embedding_values():
    pe = sinusoidal_embedding(5, 8, torch.device("cpu"), torch.float32)
    assert torch.equal(pe[0], torch.tensor([0.0, 1.0] * 4))
    torch.testing.assert_close(pe[3, 0], torch.tensor(math.sin(3.0)))
    torch.testing.assert_close(pe[3, 1], torch.tensor(math.cos(3.0)))
    torch.testing.assert_close(pe[3, 2], torch.tensor(math.sin(3.0 / 10000 ** (2 / 8))))


def test_bev_input_scales():
    """The encoder sees x / 50 m, y / 50 m, cos, sin, v / 10 m/s, size / 5 m, one-hot as it is."""
    enc = PointEncoder(20, 20, (POSITION_SCALE, POSITION_SCALE, 1, 1, SPEED_SCALE, SPEED_SCALE, SIZE_SCALE,
                                SIZE_SCALE))
    with torch.no_grad():
        enc.linear.weight.copy_(torch.eye(20))
        enc.linear.bias.zero_()
    x = torch.tensor([25.0, 100.0, 0.6, 0.8, 5.0, 20.0, 4.5, 2.0] + [0.0] * 11 + [1.0])
    want = torch.tensor([0.5, 2.0, 0.6, 0.8, 0.5, 2.0, 0.9, 0.4] + [0.0] * 11 + [1.0])
    torch.testing.assert_close(enc(x), want)


def test_image_box_class_is_one_hot_and_pixels_scaled():
    enc = PointEncoder(5, 14, (1.0,) + (PIXEL_SCALE,) * 4, one_hot_classes=10)
    with torch.no_grad():
        enc.linear.weight.copy_(torch.eye(14))
        enc.linear.bias.zero_()
    out = enc(torch.tensor([3.0, 320.0, 64.0, 640.0, 32.0]))
    want = torch.zeros(14)
    want[3] = 1.0
    want[10:] = torch.tensor([0.5, 0.1, 1.0, 0.05])
    torch.testing.assert_close(out, want)


def test_type_embedding_reaches_keys():
    """Zeroing the type embedding changes the plan: it is added to the keys."""
    net = _net()
    batch = _batch()
    with torch.no_grad():
        base = net(batch)
        net.type_embedding.weight.zero_()
        assert not torch.allclose(net(batch), base)


def test_readouts_differ_and_config_is_used():
    batch = _batch()
    outs = {}
    for readout in ("sum", "max", "mean"):
        with torch.no_grad():
            outs[readout] = _net(readout=readout)(batch)
    assert not torch.allclose(outs["sum"], outs["max"])
    assert not torch.allclose(outs["sum"], outs["mean"])


def test_bad_input_names_the_field():
    net = _net()
    batch = _batch()
    wrong = _batch("image_boxes")
    with pytest.raises(ValueError, match="'agents'.*expects 20"):
        net(wrong)
    batch.agents_type[0, 0] = 99
    with pytest.raises(ValueError, match="agents_type"):
        net(batch)
    batch = _batch()
    batch.map_type[0, 0] = -1
    with pytest.raises(ValueError, match="map_type"):
        net(batch)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("readout", "median", "readout"),
        ("heads", 3, "heads"),
        ("hidden", 33, "hidden"),
        ("agent_features", 20, "agent_features"),  # image boxes (the default) have 5
        ("dropout", 1.0, "dropout"),
        ("horizon", 0, "horizon"),
    ],
)
def test_config_validation(field, value, message):
    with pytest.raises(ValueError, match=message):
        replace(ModelConfig(), **{field: value})


def test_config_dict_round_trip_and_unknown_keys():
    cfg = ModelConfig(readout="max", agent_repr="image_boxes", agent_features=5)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert ModelConfig.from_dict({"agent_repr": "image_boxes"}).agent_features == 5
    assert ModelConfig.from_dict({"agent_repr": "bev"}).agent_features == 20
    # the default agrees with FeatureConfig's: the paper's image boxes
    assert (ModelConfig().agent_repr, ModelConfig().agent_features) == (FeatureConfig().agent_repr, FeatureConfig().agent_features)
    with pytest.raises(ValueError, match="hidden_size"):
        ModelConfig.from_dict({"hidden_size": 3})


def test_describe_reports_the_parameter_count():
    net = PlannerNet(ModelConfig())
    text = describe(net)
    n = sum(p.numel() for p in net.parameters())
    assert count_parameters(net) == n
    assert f"{n:,} trainable parameters" in text.splitlines()[0]
    parts = [int(line.split()[-1].replace(",", "")) for line in text.splitlines()[2:]]
    assert sum(parts) == n
    assert "readout=sum" in text and "hidden=256" in text


def test_untrained_network_plans_to_stay_at_the_origin():
    with torch.no_grad():
        plan = PlannerNet(tiny_config())(_batch())
    assert torch.equal(plan, torch.zeros_like(plan))


def _overfit(config: ModelConfig, steps: int, lr: float, batch: Batch) -> tuple[float, float]:
    """Fit `batch` with the imitation loss -> (initial, final) mean |error| of x and y in metres."""
    torch.manual_seed(0)
    net = PlannerNet(config)
    loss_fn = PlanningLoss(LossWeights(imitation=1.0))
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)

    def err() -> float:
        with torch.no_grad():
            return float((net(batch)[..., :2] - batch.target[..., :2]).abs().mean())

    first = err()
    for _ in range(steps):
        out = loss_fn(net(batch), batch)
        opt.zero_grad()
        out.total.backward()
        opt.step()
        sched.step()
    net.eval()
    return first, err()


def test_overfits_a_tiny_batch():
    """4 samples, 300 steps: the mean L1 error on x and y drops from metres to under 5 cm."""
    batch = random_batch(4, agents=4, map_elements=6, history=11, points=8, horizon=20, seed=1)
    first, last = _overfit(tiny_config(hidden=64, context=32, heads=4), 300, 3e-3, batch)
    assert first > 5.0
    assert last < 0.05


@pytest.mark.parametrize("readout", ["max", "mean"])
def test_other_readouts_learn(readout):
    batch = random_batch(4, agents=4, map_elements=6, history=11, points=8, horizon=20, seed=1)
    first, last = _overfit(tiny_config(hidden=64, context=32, heads=4, readout=readout), 150, 3e-3, batch)
    assert last < 0.02 * first


@pytest.mark.slow
def test_full_size_network_overfits():
    """The paper's widths (256 / 128) and an 8 s horizon."""
    batch = random_batch(4, agents=16, map_elements=32, horizon=80, seed=2)
    first, last = _overfit(ModelConfig(agent_repr="bev", agent_features=20), 300, 1e-3, batch)  # random_batch is bev
    assert first > 10.0
    assert last < 0.05


def test_block_inputs_make_one_matmul_equal_each_kinds_encoder():
    """The encoders run as one matmul over `block_inputs`: each kind's rows equal its own PointEncoder."""
    torch.manual_seed(0)
    encoders = [PointEncoder(6, 8, (50.0,)), PointEncoder(5, 8, (1.0,) + (PIXEL_SCALE,) * 4, one_hot_classes=3)]
    inputs = [torch.randn(7, 6), torch.cat([torch.randint(0, 3, (4, 1)).float(), torch.rand(4, 4) * 600], -1)]
    x = block_inputs([enc.features(p) for enc, p in zip(encoders, inputs)])
    weight = torch.cat([enc.weight_with_bias() for enc in encoders], dim=1)
    with torch.no_grad():
        joined = torch.relu(torch.nn.functional.linear(x, weight))
        torch.testing.assert_close(joined[:7], encoders[0](inputs[0]))
        torch.testing.assert_close(joined[7:], encoders[1](inputs[1]))
    assert x.shape == (11, 7 + 8) and torch.equal(x[:7, 7:], torch.zeros(7, 8))  # other kinds' columns: 0
