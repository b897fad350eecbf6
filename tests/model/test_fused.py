"""The compiled GNN-layer tail (boxplan.model.fused) against the torch ops it stands in for, and the
network's inference paths (fused tail, bf16 matmuls) against its gradient-recording one."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan.model import PlannerNet, random_batch
from boxplan.model.fused import fused_available, norm_relu_pool
from boxplan.model.network import fast_bf16_matmul, pool_points
from tests.model.helpers import tiny_config


def _torch_tail(z, mask, norm, readout, elem, point):
    """The padded torch reference: z [R, L, W] dense, mask [R, L]."""
    x = z + elem.unsqueeze(-2) + point
    h = torch.relu(norm(x))
    return h, pool_points(h, mask, readout)


def _packed(mask):
    """starts [R + 1] and position [P] of the valid points of mask [R, L], row-major."""
    element, position = mask.nonzero(as_tuple=True)
    counts = torch.bincount(element, minlength=mask.shape[0])
    return torch.nn.functional.pad(counts.cumsum(0), (1, 0)), position


@settings(max_examples=40, deadline=None)
@given(
    r=st.integers(1, 12),
    length=st.integers(1, 9),
    width=st.sampled_from([4, 16, 33]),
    readout=st.sampled_from(["sum", "max", "mean"]),
    seed=st.integers(0, 2**16),
)
def test_fused_tail_on_packed_points_matches_the_padded_torch_tail(r, length, width, readout, seed):
    gen = torch.Generator().manual_seed(seed)
    z = torch.randn(r, length, width, generator=gen) * 3
    mask = torch.rand(r, length, generator=gen) < 0.7
    mask[0] = False  # an element without valid points pools to 0
    elem = torch.randn(r, width, generator=gen)
    point = torch.randn(length, width, generator=gen)
    norm = torch.nn.LayerNorm(width)
    starts, position = _packed(mask)
    with torch.no_grad():
        norm.weight.copy_(torch.rand(width, generator=gen) + 0.5)
        norm.bias.copy_(torch.randn(width, generator=gen) * 0.3)
        want_h, want_agg = _torch_tail(z, mask, norm, readout, elem, point)
        assert fused_available(z)
        h, agg = norm_relu_pool(z[mask].clone(), starts, position, norm, readout, elem, point)
    torch.testing.assert_close(h, want_h[mask], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(agg, want_agg, rtol=1e-5, atol=1e-4)
    assert torch.equal(agg[0], torch.zeros(width))


def test_fused_tail_needs_no_grad_float32_cpu():
    z = torch.zeros(1, 4)
    assert not fused_available(z)  # grad mode on: the torch path, which autograd can follow
    with torch.no_grad():
        assert fused_available(z)
        assert not fused_available(z.double())


@pytest.mark.parametrize("readout", ["sum", "max", "mean"])
def test_inference_forward_matches_the_training_path(readout):
    torch.manual_seed(0)
    net = PlannerNet(tiny_config(readout=readout)).eval()
    torch.nn.init.normal_(net.head[-1].weight, std=0.1)
    batch = random_batch(batch_size=3, agents=5, map_elements=6, history=9, points=7, horizon=20, seed=3)
    recorded = net(batch)  # grad mode: torch ops throughout
    with torch.inference_mode():
        fused = net(batch)
    torch.testing.assert_close(fused, recorded.detach(), rtol=1e-5, atol=1e-5)


def test_bf16_precision_applies_to_inference_only():
    torch.manual_seed(0)
    net = PlannerNet(tiny_config()).eval()
    torch.nn.init.normal_(net.head[-1].weight, std=0.1)
    batch = random_batch(batch_size=2, agents=5, map_elements=6, history=9, points=7, horizon=20, seed=4)
    fp32 = net(batch).detach()
    net.set_inference_precision("bf16")
    assert torch.equal(net(batch).detach(), fp32)  # gradients recorded: always float32
    with torch.inference_mode():
        bf16 = net(batch)
    # bfloat16 keeps 8 significant bits: the GNN's relative error is a few 1e-3; plans here are a few m.
    torch.testing.assert_close(bf16, fp32, rtol=0.0, atol=0.05 * float(fp32.abs().max()) + 1e-3)
    assert torch.backends.mkldnn.matmul.fp32_precision != "bf16"  # the setting is restored


def test_inference_precision_names():
    net = PlannerNet(tiny_config())
    assert net.set_inference_precision("auto").inference_precision == ("bf16" if fast_bf16_matmul() else "fp32")
    with pytest.raises(ValueError, match="'fp32', 'bf16' or 'auto'"):
        net.set_inference_precision("fp16")


@pytest.mark.parametrize("threads", [1, 2])
def test_the_fused_tail_is_the_same_on_one_thread_and_on_two(threads):
    """One torch thread runs the serial kernel, more the parallel one: the same results to float32 rounding
    (fastmath lets numba vectorise the two compiled loops differently: numba 0.60, the floor, does)."""
    gen = torch.Generator().manual_seed(7)
    mask = torch.rand(10, 7, generator=gen) < 0.6
    z = torch.randn(int(mask.sum()), 16, generator=gen)
    starts, position = _packed(mask)
    norm = torch.nn.LayerNorm(16)
    before = torch.get_num_threads()
    try:
        with torch.no_grad():
            torch.set_num_threads(1)
            one = norm_relu_pool(z.clone(), starts, position, norm, "sum")
            torch.set_num_threads(threads)
            other = norm_relu_pool(z.clone(), starts, position, norm, "sum")
    finally:
        torch.set_num_threads(before)
    torch.testing.assert_close(one[0], other[0], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(one[1], other[1], rtol=1e-6, atol=1e-6)


ONE_THREAD_PLAN = """
import numba, torch
torch.set_num_threads(1)
from boxplan.model import PlannerNet, random_batch
from tests.model.helpers import tiny_config
net = PlannerNet(tiny_config()).eval()
with torch.no_grad():
    net(random_batch(batch_size=2, agents=5, map_elements=6, history=9, points=7, horizon=20))
try:
    print(numba.threading_layer())
except ValueError:
    print("no threading layer")
"""


def test_a_network_on_one_torch_thread_never_starts_numbas_threading_layer():
    """Its OpenMP workers spin after a parallel call, and a worker process planning on one core beside
    them ran its torch operations many times slower."""
    import subprocess
    import sys

    from tests.conftest import REPO

    done = subprocess.run([sys.executable, "-c", ONE_THREAD_PLAN], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "no threading layer"


def test_the_fused_tail_leaves_numbas_thread_count_as_it_was():
    import numba

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has a single thread here")
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        z, starts, position = torch.randn(6, 4), torch.tensor([0, 3, 6]), torch.tensor([0, 1, 2, 0, 1, 2])
        with torch.no_grad():
            norm_relu_pool(z, starts, position, torch.nn.LayerNorm(4), "max")
        assert numba.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)
        numba.set_num_threads(before)


def test_auto_precision_is_fp32_where_torch_lacks_the_bf16_setting_or_the_amx_probe(monkeypatch):
    from boxplan.model import network

    monkeypatch.delattr(torch._C._cpu, "_init_amx", raising=False)
    assert PlannerNet(tiny_config()).set_inference_precision("auto").inference_precision == "fp32"
    monkeypatch.setattr(network, "bf16_matmul_supported", lambda: False)
    with pytest.raises(ValueError, match="needs oneDNN's fp32_precision setting"):
        PlannerNet(tiny_config()).set_inference_precision("bf16")


def _image_box_net(seed: int, **kw) -> PlannerNet:
    torch.manual_seed(seed)
    net = PlannerNet(tiny_config(agent_repr="image_boxes", agent_features=5, box_classes=4, **kw)).eval()
    torch.nn.init.normal_(net.head[-1].weight, std=0.1)  # every input path reaches the plan
    return net


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**16), batch_size=st.integers(1, 3), classes=st.sampled_from([-2.0, 0.4, 2.5, 3.0, 9.0]))
def test_compiled_encoder_equals_the_torch_encoders(seed, batch_size, classes):
    """The compiled pass reads each valid point once and stands in for scale, one-hot (class indices
    rounded half to even and clamped to the classes, as torch's) and the block matmul."""
    net = _image_box_net(seed % 7)
    batch = random_batch(batch_size=batch_size, agents=5, map_elements=6, history=9, points=7, horizon=20,
                         agent_repr="image_boxes", seed=seed)
    batch.agents[..., 0] = torch.where(torch.rand(batch.agents.shape[:-1]) < 0.5, classes, batch.agents[..., 0])
    recorded, points, _, _ = net.encode_points(batch)  # gradient mode: the torch ops
    with torch.inference_mode():
        compiled, same_points, _, _ = net.encode_points(batch)
    assert torch.equal(points.element, same_points.element)
    torch.testing.assert_close(compiled, recorded.detach(), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("heads", [1, 2, 4])
@pytest.mark.parametrize("gnn", ["pool", "learned_edges"])
def test_folded_ego_attention_equals_the_descriptor_and_attention(heads, gnn):
    """With invalid elements in the batch (fewer elements in one sample) and both GNN readings."""
    net = _image_box_net(heads, heads=heads, gnn=gnn)
    batch = random_batch(batch_size=3, agents=5, map_elements=6, history=9, points=7, horizon=20,
                         agent_repr="image_boxes", seed=heads)
    batch.map_mask[0, 3:] = False
    batch.agents_mask[1, 2:] = False
    recorded = net(batch).detach()
    with torch.inference_mode():
        folded = net(batch)
    assert float(recorded.abs().max()) > 0.5
    torch.testing.assert_close(folded, recorded, rtol=1e-5, atol=1e-5)


def test_folded_attention_follows_weights_changed_in_place():
    """An optimizer step or load_state_dict changes the weights in place: the next inference plans
    with the new ones, not the composed weights of before."""
    net = _image_box_net(0)
    batch = random_batch(batch_size=2, agents=5, map_elements=6, history=9, points=7, horizon=20,
                         agent_repr="image_boxes", seed=1)
    with torch.inference_mode():
        before = net(batch)
    opt = torch.optim.SGD(net.parameters(), lr=0.5)
    net(batch).square().sum().backward()
    opt.step()
    with torch.inference_mode():
        stepped = net(batch)
    torch.testing.assert_close(stepped, net(batch).detach(), rtol=1e-5, atol=1e-5)
    assert not torch.allclose(stepped, before)
    other = _image_box_net(1)
    net.load_state_dict(other.state_dict())
    with torch.inference_mode():
        torch.testing.assert_close(net(batch), other(batch), rtol=0, atol=0)
