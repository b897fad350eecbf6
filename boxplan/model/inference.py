"""PlannerNet's pooling-GNN forward where no gradient is recorded, on float32 CPU tensors.

The same computation as the module-by-module forward (boxplan.model.network), in one chain of compiled
passes (boxplan.model.fused) and MKL matmuls on numpy views: pack the valid points, encode them, three
GNN layers (matmul, then the compiled tail), the folded ego-query attention, the head, the prior. At
batch 1 the arithmetic is small (a few thousand packed points), so the fixed costs between those passes
weighed about as much as the passes: each kind's encoder weights joined and transposed again every
call, the positional embedding's map, the type checks as a dozen small torch operations, the head's
modules, the route prior's small tensor operations. Here every weight is prepared once
(`InferenceWeights`, rebuilt when a parameter changes in place, as an optimizer step or load_state_dict
does, or is replaced), and the head and the route prior are compiled passes too.

The matmuls and the compiled passes are the ones the module-by-module no-grad forward runs, in the same
order, so up to the head the outputs are the same bit for bit; the head and the route prior sum in
another order (float32 rounding; the tests hold this path to the gradient-recording one). The local
GNN's matmuls follow PlannerNet.set_inference_precision.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from boxplan.model.config import ModelConfig
from boxplan.model.fused import (
    READOUT_CODES,
    ego_attention,
    encode_packed,
    first_bad_type,
    head_plans,
    norm_relu_pool_arrays,
    pack_indices,
    route_plans,
    segment_starts,
)
from boxplan.model.prior import CRUISE_ACCEL, apply_prior
from boxplan.scene.batch import Batch
from boxplan.scene.scenario import NUM_AGENT_TYPES, NUM_MAP_TYPES

if TYPE_CHECKING:
    from boxplan.model.network import PlannerNet


@dataclass
class InferenceWeights:
    """PlannerNet's weights as the inference chain reads them (float32, C-contiguous).

    inv_scales, encoders, classes: per kind (ego, agents, map) the encoder's input scales [F], its
    weight transposed with the bias as the last row [F' + 1, D], its class count (encode_packed).
    node, aggregate: per GNN layer the node map's weight [W, Fin] and the aggregate map's [W, W] (None
    for the first layer), torch tensors for F.linear; bias: the node map's bias [W] (a tensor).
    norms: per layer its LayerNorm's (weight [W], bias [W], eps). folded: PlannerNet.folded_attention;
    eps: the context LayerNorm's. head: (W1 [D, C], b1 [D], W2 [T * 3, D], b2 [T * 3], OUTPUT_SCALE
    [3]). point_terms: per point count L and inference precision, the positional embedding through the
    first layer's map with its bias, [L, W] (filled on first use, in that precision's matmul). zeros:
    [n, W] zeros, the element term of the first layer and the point term of the later ones (grown to
    the most rows asked for; each call reads its first rows).
    """

    inv_scales: tuple[np.ndarray, ...]
    encoders: tuple[np.ndarray, ...]
    classes: tuple[int, ...]
    node: tuple[Tensor, ...]
    aggregate: tuple[Tensor | None, ...]
    bias: tuple[Tensor, ...]
    norms: tuple[tuple[np.ndarray, np.ndarray, np.float32], ...]
    folded: tuple[np.ndarray, ...]
    eps: float
    head: tuple[np.ndarray, ...]
    point_terms: dict[tuple[int, str], np.ndarray] = field(default_factory=dict)
    zeros: np.ndarray | None = None

    def point_term(self, length: int, hidden: int, precision: str) -> np.ndarray:
        """[L, W]: node(pe) = W_node pe + b of the first layer, for L point indices (called inside the
        GNN's matmul precision, which `precision` names)."""
        key = (length, precision)
        if key not in self.point_terms:
            from boxplan.model.network import sinusoidal_embedding

            pe = sinusoidal_embedding(length, hidden, torch.device("cpu"), torch.float32)
            self.point_terms[key] = np.ascontiguousarray(F.linear(pe, self.node[0], self.bias[0]).numpy())
        return self.point_terms[key]

    def zero_term(self, rows: int) -> np.ndarray:
        """[max(rows, 1), W] zeros (a view of one array kept for all row counts)."""
        rows = max(rows, 1)
        if self.zeros is None or self.zeros.shape[0] < rows:
            self.zeros = np.zeros((rows, self.node[0].shape[0]), dtype=np.float32)
        return self.zeros[:rows]


def _array(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().numpy())


WATCHED = (("ego_encoder", "linear"), ("agent_encoder", "linear"), ("map_encoder", "linear"), ("gnn",),
           ("descriptor",), ("type_embedding",), ("query",), ("key",), ("value",), ("attn_out",),
           ("context_norm",), ("head",))
"""The submodules whose parameters the chain reads, as paths of names from the PlannerNet (the
attention's are read by PlannerNet.folded_attention when the weights are prepared)."""


def _watch(model: PlannerNet) -> tuple[list, list]:
    """Where the chain's parameters live: (modules [(parent's _modules dict, name, module)], parameters
    [(a module's _parameters dict, name)]) of the WATCHED submodules and everything below them. Read
    through these plain dicts, a parameter or module replaced by another is seen at the cost of a dict
    lookup (Module.__getattr__ and model.parameters() cost more than a batch-1 head's arithmetic)."""
    modules, params = [], []
    for path in WATCHED:
        module = model
        for name in path:
            modules.append((module._modules, name, module._modules[name]))
            module = module._modules[name]
        stack = [module]
        while stack:
            m = stack.pop()
            params.extend((m._parameters, name) for name, p in m._parameters.items() if p is not None)
            modules.extend((m._modules, name, child) for name, child in m._modules.items())
            stack.extend(m._modules.values())
    return modules, params


def _parameters(model: PlannerNet) -> list[Tensor]:
    """The chain's parameters as they are now (the watch list built again where a module was replaced)."""
    watch = model.__dict__.get("_inference_watch")
    if watch is None or any(d.get(name) is not m for d, name, m in watch[0]):
        watch = _watch(model)
        model.__dict__["_inference_watch"] = watch
    return [d[name] for d, name in watch[1]]


def inference_weights(model: PlannerNet) -> InferenceWeights:
    """The model's InferenceWeights, kept until a parameter changes (its version counter or storage);
    inference tensors have no version counter to watch, so weights made under inference_mode are
    prepared again on each call."""
    params = _parameters(model)
    try:
        key = tuple((p.data_ptr(), p._version) for p in params)
    except RuntimeError:  # an inference tensor: no version counter
        key = None
    cached = model.__dict__.get("_inference_weights")
    if key is not None and cached is not None and cached[0] == key:
        return cached[1]
    with torch.no_grad():
        encoders = (model.ego_encoder, model.agent_encoder, model.map_encoder)
        head_in, head_out = model.head[0], model.head[-1]
        weights = InferenceWeights(
            inv_scales=tuple(_array(e.inv_scale) for e in encoders),
            encoders=tuple(_array(e.weight_with_bias().t()) for e in encoders),
            classes=tuple(e.one_hot_classes for e in encoders),
            node=tuple(layer.node.weight.detach() for layer in model.gnn),
            aggregate=tuple(None if layer.aggregate is None else layer.aggregate.weight.detach() for layer in model.gnn),
            bias=tuple(layer.node.bias.detach() for layer in model.gnn),
            norms=tuple((_array(layer.norm.weight), _array(layer.norm.bias), np.float32(layer.norm.eps))
                        for layer in model.gnn),
            folded=model.folded_attention(),
            eps=model.context_norm.eps,
            head=(_array(head_in.weight), _array(head_in.bias), _array(head_out.weight), _array(head_out.bias),
                  _array(model.output_scale.float())),
        )
    if key is not None:
        model.__dict__["_inference_weights"] = (key, weights)
    return weights


def check_types(agents_mask: np.ndarray, agents_type: np.ndarray, map_mask: np.ndarray, map_type: np.ndarray) -> None:
    """Raise ValueError naming the field where a valid element's type is outside its range
    (PlannerNet.check_batch's type check)."""
    for name, mask, types, count in (("agents_type", agents_mask, agents_type, NUM_AGENT_TYPES),
                                     ("map_type", map_mask, map_type, NUM_MAP_TYPES)):
        if first_bad_type(mask, types, count):
            raise ValueError(f"Batch field '{name}' holds values outside [0, {count}) at valid elements")


def packed_forward(model: PlannerNet, batch: Batch) -> Tensor:
    """Batch -> plan [B, T, 3], as PlannerNet.forward, for a pooling-GNN network without a gradient to
    record (PlannerNet.forward decides; its shape checks come first)."""
    cfg = model.config
    w = inference_weights(model)
    masks = [np.ascontiguousarray(m.numpy()) for m in (batch.ego_history_mask, batch.agents_mask, batch.map_mask)]
    agents_type, map_type = (np.ascontiguousarray(t.numpy()) for t in (batch.agents_type, batch.map_type))
    check_types(masks[1], agents_type, masks[2], map_type)
    from boxplan.model.network import AGENT_TYPE_OFFSET, MAP_TYPE_OFFSET

    sources, order, _, position, counts, types, valid = pack_indices(
        *masks, agents_type, map_type, AGENT_TYPE_OFFSET, MAP_TYPE_OFFSET)
    data = tuple(np.ascontiguousarray(d.reshape(-1, d.shape[-1]).numpy())
                 for d in (batch.ego_history, batch.agents, batch.map_points))
    single = batch.agents.shape[0] == 1  # kind-major rows are in element order for one sample
    encoded = encode_packed(data, sources, None if single else order, w.inv_scales, w.encoders, w.classes)
    starts, length = segment_starts(counts, position)
    with model.gnn_matmul_precision():
        agg = _pooling_gnn(w, torch.from_numpy(encoded), starts, position, length, cfg, model.inference_precision)
    b, e = valid.shape
    context = ego_attention(agg.reshape(b, e, agg.shape[1]), valid, types, w.folded, cfg.heads, w.eps)
    out = head_plans(context, w.head).reshape(b, cfg.horizon, 3)
    if cfg.prior == "route" and cfg.max_lateral_accel <= 0 and batch.route_path is not None:
        return torch.from_numpy(route_plans(out, batch.ego_state.numpy(), np.ascontiguousarray(batch.route_path.numpy()),
                                            cfg.dt, cfg.cruise_speed, CRUISE_ACCEL))
    return apply_prior(torch.from_numpy(out), batch.ego_state, cfg.dt, cfg.prior, batch.route_path, cfg.cruise_speed,
                       cfg.max_lateral_accel)


def _pooling_gnn(w: InferenceWeights, encoded: Tensor, starts: np.ndarray, position: np.ndarray, length: int,
                 cfg: ModelConfig, precision: str) -> np.ndarray:
    """PlannerNet.pooling_gnn on arrays: encoded [P, D] -> the last layer's readout per element [R, W]."""
    layers = len(w.node)
    pools = [cfg.aggregate] * (layers - 1) + [cfg.readout]
    elements = starts.shape[0] - 1
    h = encoded
    agg = None
    for i in range(layers):
        z = np.ascontiguousarray(F.linear(h, w.node[i]).numpy())
        if i == 0:
            elem, point = w.zero_term(elements), w.point_term(length, encoded.shape[1], precision)
        else:
            elem = np.ascontiguousarray(F.linear(torch.from_numpy(agg), w.aggregate[i], w.bias[i]).numpy())
            point = w.zero_term(length)
        agg = np.empty((elements, z.shape[1]), dtype=np.float32)
        gamma, beta, eps = w.norms[i]
        norm_relu_pool_arrays(z, starts, position, elem, point, gamma, beta, eps, READOUT_CODES[pools[i]], agg)
        h = torch.from_numpy(z)
    return agg
