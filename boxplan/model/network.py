"""PlannerNet: the paper's element-GNN + ego-query attention planner on a Batch.

Elements: the ego (its H history steps are one element of H points), every agent (H points) and every
map element (P points). Data flow, with E = 1 + N + M elements and L = max(H, P) points per element:

1. pack the valid points (`pack_elements`): only valid entries of the Batch are read, as rows of one
   [P, F] tensor per kind, each element's rows contiguous and in point order (PackedPoints); an
   element's slot is its place among its sample's valid elements of its kind, E = 1 + K_agents +
   K_map with K the largest valid count in the batch. Every later tensor then has the same shape and
   content whatever padding the Batch carried, so adding padded points or elements leaves the output
   bit-for-bit unchanged (same shapes, same reduction order), garbage (NaN, huge values) there is
   never read, and no work is spent on padding: the shared logs' samples fill about half of the
   agent and map slots.
2. per-kind point encoder: fixed input scales (see config.py), Linear -> ReLU to `hidden`. The kinds
   have different feature sizes; `block_inputs` puts each kind's rows in its own columns of one
   [P, sum F] tensor (zeros elsewhere), so all three encoders are one matmul with their weights side
   by side: [P, D]. Without a gradient to record one compiled pass does the same from the valid
   points' few features (boxplan.model.fused.encode_packed): no kind pays for the others' columns.
3. a sinusoidal embedding of each point's index, added to the first layer's input.
4. local GNN, `gnn_layers` layers over each element's points (VectorNet's polyline subgraph; Urban
   Driver's local subgraph is the same with a max readout). Each layer: node MLP (Linear -> LayerNorm
   -> ReLU) to D/2; pool over the element's valid points (`aggregate`, VectorNet's max by default);
   the next layer's input is the node feature concatenated with its element's aggregate (D/2 + D/2 =
   D), projected by the next node MLP. That projection is computed as W_node h_i + (W_agg a + b), the
   same linear map on the concatenation, so the aggregate half costs one matmul per element, not per
   point; likewise the positional embedding passes through the first layer once per point index. The
   pools are segment reductions over each element's rows. Without a gradient to record, each layer's
   tail (add, LayerNorm, ReLU, pool) is one compiled pass (fused.py), and the layers' matmuls may run
   from bfloat16-rounded inputs (`set_inference_precision`). The last layer pools with `readout` (the
   paper: sum), the element readout, lifted to a D-d descriptor by a linear map: [B, E, D].
   With ModelConfig.gnn = "learned_edges" the layers are instead attention over each element's points,
   whose edge weights are learned (boxplan.model.gnn; the packed rows are laid out [B * E, L, D] for
   it), and `readout` is again the final readout.
5. attention: the ego descriptor is the query; all valid element descriptors are values, and keys
   after adding a type embedding (ego / agent type / map type); multi-head; context = LayerNorm(query
   projection + attention output), [B, C]. Without a gradient to record, the descriptor's lift is
   composed into the query, key and value maps (PlannerNet.folded_attention) and the one query's
   attention is one compiled pass over the readouts (boxplan.model.fused.ego_attention): per element
   2 x heads x D/2 multiply-adds instead of three D-wide matmul rows.
6. head: MLP to T x 3 (its last layer initialised to zero), scaled by OUTPUT_SCALE: the plan
   [B, T, 3] (x, y, yaw) in the ego frame at t0, or, with a kinematic prior (ModelConfig.prior), the
   residual to the prior's rollout from Batch.ego_state: in x / y / yaw to the straight priors, along /
   across Batch.route_path to the route prior (boxplan.model.prior).

Without a gradient to record, on float32 CPU tensors (`PlannerNet.packed_inference`), the pooling
network's forward is boxplan.model.inference.packed_forward: steps 1-6 as one chain of the same
compiled passes and matmuls on weights prepared once per change of the parameters, with the head and
the route prior compiled too.

`forward` returns the plan only; losses live in boxplan.losses.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from boxplan.model.config import (
    BEV_SCALES,
    EGO_SCALES,
    MAP_SCALES,
    OUTPUT_SCALE,
    PIXEL_SCALE,
    ModelConfig,
)
from boxplan.model.fused import ego_attention, encode_packed, fused_available, norm_relu_pool, pack_indices
from boxplan.model.gnn import LearnedEdgeLayer, learned_edge_nodes
from boxplan.model.inference import packed_forward
from boxplan.model.prior import apply_prior
from boxplan.scene.batch import EGO_FEATURES, Batch
from boxplan.scene.scenario import NUM_AGENT_TYPES, NUM_MAP_TYPES

# Type ids for the key embedding: 0 the ego, then the agent types, then the map types.
AGENT_TYPE_OFFSET = 1
MAP_TYPE_OFFSET = 1 + NUM_AGENT_TYPES
NUM_ELEMENT_TYPES = 1 + NUM_AGENT_TYPES + NUM_MAP_TYPES


class PointEncoder(nn.Module):
    """Per-point input layer of one element kind: fixed scales, Linear, ReLU.

    `scales` divides the leading features (the rest are used as they are). With `one_hot_classes` > 0
    the first feature is a class index, replaced by its one-hot code before the linear layer.
    """

    def __init__(self, in_features: int, hidden: int, scales: tuple[float, ...], one_hot_classes: int = 0):
        super().__init__()
        inv = torch.ones(in_features)
        inv[: len(scales)] = 1.0 / torch.tensor(scales)
        self.register_buffer("inv_scale", inv, persistent=False)
        self.one_hot_classes = one_hot_classes
        width = in_features - 1 + one_hot_classes if one_hot_classes else in_features
        self.linear = nn.Linear(width, hidden)

    def features(self, x: Tensor) -> Tensor:
        """[..., F] -> the linear layer's input [..., F'] (scaled; the class one-hot where configured)."""
        x = x * self.inv_scale
        if self.one_hot_classes:
            cls = x[..., 0].round().long().clamp(0, self.one_hot_classes - 1)
            x = torch.cat([F.one_hot(cls, self.one_hot_classes).to(x.dtype), x[..., 1:]], dim=-1)
        return x

    def weight_with_bias(self) -> Tensor:
        """[D, F' + 1]: the bias as the weight of a constant-1 input feature."""
        return torch.cat([self.linear.weight, self.linear.bias.unsqueeze(1)], dim=1)

    def forward(self, x: Tensor) -> Tensor:
        """[..., F] -> [..., D]."""
        x = self.features(x)
        ones = torch.ones(x.shape[:-1] + (1,), dtype=x.dtype, device=x.device)
        return F.relu(F.linear(torch.cat([x, ones], dim=-1), self.weight_with_bias()), inplace=True)


def block_inputs(parts: list[Tensor]) -> Tensor:
    """All element kinds' encoder inputs as one tensor, each kind in its own columns.

    parts: per kind [Pk, Fk] packed points -> [sum Pk, sum(Fk + 1)]: kind k's rows hold its features
    and a constant 1 (for its bias) in its own column block, exact zeros elsewhere. One linear map with
    the kinds' weights side by side is then each kind's own encoder (the zeros add exactly nothing), in
    one matmul and without joining D-wide tensors.
    """
    rows = sum(p.shape[0] for p in parts)
    width = sum(p.shape[-1] + 1 for p in parts)
    x = parts[0].new_zeros(rows, width)
    row = col = 0
    for p in parts:
        k, f = p.shape
        x[row : row + k, col : col + f] = p
        x[row : row + k, col + f] = 1.0
        row, col = row + k, col + f + 1
    return x


@dataclass(frozen=True)
class PackedPoints:
    """Which element and point index each packed row is: the GNN's valid points as rows of [P, ...].

    element:  [P] int64, the row's element in the flat [B * E] element order; rows are sorted by it
              (each element's rows contiguous, in point order).
    position: [P] int64, the row's point index (its history step or polyline point).
    counts:   [B * E] int64, rows per element (0 for an element without valid points).
    starts:   [B * E + 1] int64, element r's rows are starts[r]:starts[r + 1].
    length:   L, one past the largest point index.
    order:    [P] int64, the rows' order from the kinds' rows joined (ego, agents, map), or None where
              that is already element order (one sample).
    """

    element: Tensor
    position: Tensor
    counts: Tensor
    starts: Tensor
    length: int
    order: Tensor | None

    @property
    def elements(self) -> int:
        return self.counts.shape[0]

    def to_dense(self, rows: Tensor) -> tuple[Tensor, Tensor]:
        """rows [P, F] -> [B * E, L, F] with zeros at invalid points, and the mask [B * E, L]."""
        dense = rows.new_zeros(self.elements, self.length, rows.shape[-1])
        dense = dense.index_put((self.element, self.position), rows)
        mask = torch.zeros(self.elements, self.length, dtype=torch.bool, device=rows.device)
        mask[self.element, self.position] = True
        return dense, mask


def pack_elements(batch: Batch) -> tuple[list[Tensor], PackedPoints, Tensor, Tensor]:
    """The batch's valid points, packed: per kind (ego, agents, map) its rows [Pk, F] (joined, then
    taken in PackedPoints.order, they are the packed rows), the PackedPoints of all rows, and the
    elements' type ids [B, E] (0 the ego, then AGENT_TYPE_OFFSET + agent type, MAP_TYPE_OFFSET + map
    type; 0 at empty slots) and validity [B, E] (the ego always valid), with E = 1 + K_agents + K_map,
    K a kind's largest number of valid elements in the batch (an element is valid if any point is).

    The rows' element order is the sample, then the ego, the agents and the map elements in their
    order in the Batch, each valid element in the next slot of its kind: the same whatever padding the
    Batch carries, so padding never changes a plan. Only valid entries are read, so garbage (NaN, huge
    values) in the padding never reaches the network. The indices come from one compiled pass over
    the masks (boxplan.model.fused.pack_indices), on the CPU.
    """
    sources, points, types, valid = pack_sources(batch)
    device = batch.agents.device
    rows = [d.reshape(-1, d.shape[-1]).index_select(0, torch.from_numpy(s).to(device))
            for d, s in zip(element_data(batch), sources)]
    return rows, points, types, valid


def element_data(batch: Batch) -> tuple[Tensor, Tensor, Tensor]:
    """The per-point fields of each element kind: ego history, agents, map points."""
    return batch.ego_history, batch.agents, batch.map_points


def pack_sources(batch: Batch) -> tuple[tuple[np.ndarray, ...], PackedPoints, Tensor, Tensor]:
    """`pack_elements` without the rows: per kind the flat indices [Pk] int64 of its valid points
    into the field's [B * N * L] points (in packed order within the kind), then as pack_elements."""
    masks = [np.ascontiguousarray(m.detach().cpu().numpy())
             for m in (batch.ego_history_mask, batch.agents_mask, batch.map_mask)]
    types_in = [np.ascontiguousarray(t.detach().cpu().numpy()) for t in (batch.agents_type, batch.map_type)]
    sources, order, element, position, counts, types, valid = pack_indices(
        *masks, *types_in, AGENT_TYPE_OFFSET, MAP_TYPE_OFFSET)
    device = batch.agents.device

    def tensor(a: np.ndarray) -> Tensor:
        return torch.from_numpy(a).to(device)

    element_t, position_t, counts_t = tensor(element), tensor(position), tensor(counts)
    starts = F.pad(counts_t.cumsum(0), (1, 0))
    length = int(position.max()) + 1 if position.size else 0
    single = batch.agents.shape[0] == 1  # kind-major rows are in element order for one sample
    points = PackedPoints(element_t, position_t, counts_t, starts, length, None if single else tensor(order))
    return sources, points, tensor(types), tensor(valid)


class GNNLayer(nn.Module):
    """One local GNN layer: node MLP on [node, aggregate], then aggregate over the element's points.

    The node MLP's linear map on the concatenation [h_i, a] is W_node h_i + W_agg a + b; the second and
    third terms are the same for every point of an element and are added as one [R, W] term.
    """

    def __init__(self, in_features: int, width: int, takes_aggregate: bool):
        super().__init__()
        self.node = nn.Linear(in_features, width)
        self.aggregate = nn.Linear(width, width, bias=False) if takes_aggregate else None
        self.norm = nn.LayerNorm(width)

    def forward(self, x: Tensor, agg: Tensor | None, points: PackedPoints, pool: str) -> tuple[Tensor, Tensor]:
        """x [P, Fin] packed nodes, agg [R, W] or None -> nodes [P, W], their `pool` per element [R, W]."""
        z = F.linear(x, self.node.weight)  # no bias: it rides on the per-element term
        if self.aggregate is not None and agg is not None:
            return self.finish(z, points, pool, element_term=F.linear(agg, self.aggregate.weight, self.node.bias))
        return self.finish(z, points, pool, element_term=self.node.bias.expand(points.elements, -1))

    def finish(
        self, z: Tensor, points: PackedPoints, pool: str, element_term: Tensor | None = None,
        point_term: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """The layer after its linear map: z [P, W] plus element_term [R, W] (by each row's element) and
        point_term [L, W] (by each row's position; the bias rides on one of them), then LayerNorm, ReLU,
        and the pool over each element's rows. Without a gradient to record this is one compiled pass
        (boxplan.model.fused)."""
        if fused_available(z):
            return norm_relu_pool(z, points.starts, points.position, self.norm, pool, element_term, point_term)
        if element_term is not None:  # repeat_interleave: rows are in element order; faster than a gather
            z = z.add_(element_term.repeat_interleave(points.counts, dim=0, output_size=z.shape[0]))
        if point_term is not None:
            z = z.add_(point_term[points.position])
        h = F.relu(self.norm(z), inplace=True)
        return h, segment_pool(h, points, pool)


def segment_pool(h: Tensor, points: PackedPoints, pool: str) -> Tensor:
    """Pool packed rows h [P, W] over each element's rows -> [R, W] (0 for an element without rows).

    `max` starts from 0, exact because h comes out of a ReLU (h >= 0). (Of torch's ways, index_add
    was the fastest sum and segment_reduce the fastest max, forward and backward.)"""
    if pool == "max":
        return torch.segment_reduce(h, "max", lengths=points.counts, unsafe=True, initial=0.0)
    total = h.new_zeros(points.elements, h.shape[-1]).index_add(0, points.element, h)
    if pool == "mean":
        return total / points.counts.clamp(min=1).unsqueeze(1).to(h.dtype)
    return total


def pool_points(h: Tensor, mask: Tensor, readout: str) -> Tensor:
    """Aggregate [B, E, L, W] over each element's valid points (mask [B, E, L]) -> [B, E, W].

    `h` is the network's own finite output (garbage in the Batch never reaches the encoders), so
    weighting by the 0/1 mask in a batched matmul is exact (x * 0 == 0 for finite x) and several times
    faster than a where + sum. `max` uses where; it is exact because h comes out of a ReLU (h >= 0).
    An element without valid points gets 0 in every mode.
    """
    if readout == "max":
        return torch.where(mask.unsqueeze(-1), h, torch.zeros((), dtype=h.dtype, device=h.device)).amax(dim=-2)
    weights = mask.to(h.dtype)
    total = torch.matmul(weights.unsqueeze(-2), h).squeeze(-2)
    if readout == "mean":
        return total / weights.sum(dim=-1, keepdim=True).clamp(min=1.0)
    return total


@functools.lru_cache(maxsize=16)
def _embedding_table(length: int, dim: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    with torch.inference_mode(False):  # a plain tensor, usable where gradients are recorded too
        pos = torch.arange(length, device=device, dtype=torch.float32).unsqueeze(1)
        freq = torch.exp(torch.arange(0, dim, 2, device=device, dtype=torch.float32) * (-math.log(10000.0) / dim))
        pe = torch.zeros(length, dim, device=device, dtype=torch.float32)
        pe[:, 0::2] = torch.sin(pos * freq)
        pe[:, 1::2] = torch.cos(pos * freq)
        return pe.to(dtype)


def sinusoidal_embedding(length: int, dim: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """[length, dim] sin / cos of the point index at geometric frequencies (Transformer style); the
    same (read-only) tensor for the same arguments."""
    return _embedding_table(int(length), int(dim), torch.device(device), dtype)


class PlannerNet(nn.Module):
    """The paper's planner: element encoders, local GNN, ego-query attention, MLP head.

    forward(batch) -> plan [B, T, 3]: x, y (m) and yaw (rad) at steps dt..T*dt, ego frame at t0.
    """

    def __init__(self, config: ModelConfig = ModelConfig()):
        super().__init__()
        self.config = config
        d, half, c = config.hidden, config.hidden // 2, config.context
        self.ego_encoder = PointEncoder(EGO_FEATURES, d, EGO_SCALES)
        if config.agent_repr == "bev":
            self.agent_encoder = PointEncoder(config.agent_features, d, BEV_SCALES)
        else:
            self.agent_encoder = PointEncoder(
                config.agent_features, d, (1.0,) + (PIXEL_SCALE,) * 4, one_hot_classes=config.box_classes
            )
        self.map_encoder = PointEncoder(config.map_features, d, MAP_SCALES)  # the route flag as it is
        if config.gnn == "learned_edges":
            self.gnn = nn.ModuleList([LearnedEdgeLayer(d if i == 0 else half, half) for i in range(config.gnn_layers)])
        else:
            self.gnn = nn.ModuleList(
                [GNNLayer(d if i == 0 else half, half, takes_aggregate=i > 0) for i in range(config.gnn_layers)]
            )
        self.descriptor = nn.Linear(half, d)
        self.type_embedding = nn.Embedding(NUM_ELEMENT_TYPES, d)
        self.query = nn.Linear(d, c)
        self.key = nn.Linear(d, c, bias=False)  # a key bias only shifts all scores alike: no gradient
        self.value = nn.Linear(d, c)
        self.attn_out = nn.Linear(c, c)
        self.context_norm = nn.LayerNorm(c)
        self.head = nn.Sequential(
            nn.Linear(c, d), nn.ReLU(), nn.Dropout(config.dropout), nn.Linear(d, config.horizon * 3)
        )
        # The last layer starts at zero: an untrained network plans to stay at the origin instead of
        # a random +-50 m offset, which makes the early L1 gradients far more useful.
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)
        self.register_buffer("output_scale", torch.tensor(OUTPUT_SCALE), persistent=False)
        self.inference_precision = "fp32"

    def set_inference_precision(self, precision: str) -> PlannerNet:
        """Precision of the local GNN's matmuls when no gradient is recorded: "fp32" (the default),
        "bf16", or "auto" (bf16 where the CPU has AMX, else fp32).

        With "bf16", oneDNN rounds the matmul inputs of the three GNN layers to bfloat16 and
        accumulates in float32 (on CPUs with AMX about 3 times faster than float32). Everything else
        stays float32: the input encoder (so positions keep their resolution), LayerNorms, pooling,
        attention and head (so the plan is not rounded). Training, and any forward that records
        gradients, always computes in float32. On the fitted benchmark networks plans moved by at most
        2.2 mm and 2.8 cm (two fits; README).
        """
        if precision == "auto":
            precision = "bf16" if fast_bf16_matmul() else "fp32"
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"inference precision must be 'fp32', 'bf16' or 'auto', got {precision!r}")
        if precision == "bf16" and not bf16_matmul_supported():
            raise ValueError(
                f"inference precision 'bf16' needs oneDNN's fp32_precision setting (torch >= 2.9 with "
                f"mkldnn), which torch {torch.__version__} here lacks; use 'fp32' or 'auto'"
            )
        self.inference_precision = precision
        return self

    def gnn_matmul_precision(self) -> contextlib.AbstractContextManager:
        """The context the GNN's matmuls run in (see set_inference_precision)."""
        if self.inference_precision == "bf16" and not torch.is_grad_enabled():
            return bf16_matmuls()
        return contextlib.nullcontext()

    def check_batch(self, batch: Batch) -> None:
        """Raise ValueError naming the field when `batch` does not fit this network."""
        self.check_features(batch)
        for name, types, mask, count in (
            ("agents_type", batch.agents_type, batch.agents_mask, NUM_AGENT_TYPES),
            ("map_type", batch.map_type, batch.map_mask, NUM_MAP_TYPES),
        ):
            bad = mask.any(dim=-1) & ((types < 0) | (types >= count))
            if bool(bad.any()):
                raise ValueError(f"Batch field '{name}' holds values outside [0, {count}) at valid elements")

    def check_features(self, batch: Batch) -> None:
        """check_batch's feature sizes (the types are checked where the batch is packed)."""
        fm = batch.map_points.shape[-1]
        if fm != self.config.map_features:
            raise ValueError(
                f"Batch field 'map_points' has {fm} features per point, the model expects "
                f"{self.config.map_features} (x, y, tangent{', route flag' if self.config.map_features > 4 else ''}): "
                "shape [B, M, P, Fm]"
            )
        fa = batch.agents.shape[-1]
        if fa != self.config.agent_features:
            raise ValueError(
                f"Batch field 'agents' has {fa} features per step, the model expects "
                f"{self.config.agent_features} ({self.config.agent_repr!r} agents): shape [B, N, H, Fa]"
            )

    def packed_inference(self, batch: Batch) -> bool:
        """True when forward runs boxplan.model.inference's chain: the pooling GNN, float32 weights and
        batch on the CPU, no gradient to record, no dropout to draw."""
        return (self.config.gnn == "pool" and fused_available(batch.agents)
                and self.ego_encoder.linear.weight.dtype == torch.float32
                and not (self.training and self.config.dropout > 0))

    def forward(self, batch: Batch) -> Tensor:
        """Batch -> plan [B, T, 3]."""
        if self.packed_inference(batch):
            self.check_features(batch)
            return packed_forward(self, batch)
        self.check_batch(batch)
        agg, types, valid = self.readouts(batch)
        if fused_available(agg) and not (self.training and self.config.dropout > 0):
            folded = self.folded_attention()
            context = torch.from_numpy(ego_attention(
                np.ascontiguousarray(agg.numpy()), valid.numpy(), types.numpy(), folded, self.config.heads,
                self.context_norm.eps))
        else:
            desc = self.descriptor(agg)
            desc = torch.where(valid.unsqueeze(-1), desc, torch.zeros((), dtype=desc.dtype, device=desc.device))
            context = self.attend(desc, types, valid)
        out = self.head(context).view(-1, self.config.horizon, 3) * self.output_scale
        cfg = self.config
        return apply_prior(out, batch.ego_state, cfg.dt, cfg.prior, batch.route_path, cfg.cruise_speed,
                           cfg.max_lateral_accel)

    def encode_elements(self, batch: Batch) -> tuple[Tensor, Tensor, Tensor]:
        """Element descriptors [B, E, D], type ids [B, E] and validity [B, E] (the ego always valid)."""
        agg, types, valid = self.readouts(batch)
        desc = self.descriptor(agg)
        desc = torch.where(valid.unsqueeze(-1), desc, torch.zeros((), dtype=desc.dtype, device=desc.device))
        return desc, types, valid

    def readouts(self, batch: Batch) -> tuple[Tensor, Tensor, Tensor]:
        """The local GNN's readout per element [B, E, D/2], type ids [B, E] and validity [B, E]."""
        encoded, points, types, valid = self.encode_points(batch)
        pe = sinusoidal_embedding(points.length, self.config.hidden, encoded.device, encoded.dtype)
        with self.gnn_matmul_precision():
            if self.config.gnn == "learned_edges":
                dense, mask = points.to_dense(encoded)
                agg = pool_points(learned_edge_nodes(self.gnn, dense + pe, mask), mask, self.config.readout)
            else:
                agg = self.pooling_gnn(encoded, pe, points)
        b, e = valid.shape
        return agg.view(b, e, agg.shape[-1]), types, valid

    def encode_points(self, batch: Batch) -> tuple[Tensor, PackedPoints, Tensor, Tensor]:
        """The point encoders on the batch's valid points: encoded [P, D] packed rows, their
        PackedPoints, the elements' type ids [B, E] and validity [B, E]. Without a gradient to record,
        on float32 CPU tensors, one compiled pass reads each valid point's features straight from the
        Batch (boxplan.model.fused.encode_packed); else the torch ops autograd follows."""
        encoders = (self.ego_encoder, self.agent_encoder, self.map_encoder)
        if fused_available(batch.agents) and self.ego_encoder.linear.weight.dtype == torch.float32:
            sources, points, types, valid = pack_sources(batch)
            data = [np.ascontiguousarray(d.detach().reshape(-1, d.shape[-1]).numpy()) for d in element_data(batch)]
            order = None if points.order is None else points.order.numpy()
            encoded = encode_packed(
                tuple(data), sources, order, tuple(enc.inv_scale.numpy() for enc in encoders),
                tuple(enc.weight_with_bias().detach().t().contiguous().numpy() for enc in encoders),
                tuple(enc.one_hot_classes for enc in encoders),
            )
            return torch.from_numpy(encoded), points, types, valid
        rows, points, types, valid = pack_elements(batch)
        x = block_inputs([enc.features(r) for enc, r in zip(encoders, rows)])
        if points.order is not None:
            x = x[points.order]
        weight = torch.cat([enc.weight_with_bias() for enc in encoders], dim=1)
        return F.relu(F.linear(x, weight), inplace=True), points, types, valid  # [P, D]

    def pooling_gnn(self, encoded: Tensor, pe: Tensor, points: PackedPoints) -> Tensor:
        """The VectorNet-style GNN (`gnn = "pool"`): encoded [P, D] packed points, pe [L, D] -> the last
        layer's readout per element [R, D/2]. Layers before the last pool with `aggregate`."""
        first = self.gnn[0]
        pools = [self.config.aggregate] * (len(self.gnn) - 1) + [self.config.readout]
        # The positional embedding (and the bias) goes through the first layer's linear map once per
        # point index: node(x + pe) = W x + (W pe + b).
        pe = F.linear(pe, first.node.weight, first.node.bias)
        h, agg = first.finish(F.linear(encoded, first.node.weight), points, pools[0], point_term=pe)
        for layer, pool in zip(self.gnn[1:], pools[1:]):
            h, agg = layer(h, agg, points, pool)
        return agg

    def folded_attention(self) -> tuple[np.ndarray, ...]:
        """The descriptor composed into the attention's query, key and value maps, for
        boxplan.model.fused.ego_attention: (A_q, c_q, A_k, c_k, A_v, c_v, W_o, b_o, LayerNorm weight,
        bias) float32 arrays, A = W W_d [C, D/2] and c = W b_d (+ b) [C]; the key's c_k [types, C] =
        W_k (b_d + type embedding). Composed in float64, so each is the rounding of the exact product.
        Kept until a parameter changes (its version counter or storage), so a forward pays it once."""
        params = (self.descriptor.weight, self.descriptor.bias, self.type_embedding.weight, self.query.weight,
                  self.query.bias, self.key.weight, self.value.weight, self.value.bias, self.attn_out.weight,
                  self.attn_out.bias, self.context_norm.weight, self.context_norm.bias)
        inference = any(p.is_inference() for p in params)  # no version counter to watch: not kept
        key = None if inference else tuple((p.data_ptr(), p._version) for p in params)
        cached = getattr(self, "_folded", None)
        if key is not None and cached is not None and cached[0] == key:
            return cached[1]
        with torch.no_grad():
            wd, bd, emb, wq, bq, wk, wv, bv = (p.detach().double() for p in params[:8])
            parts = (wq @ wd, wq @ bd + bq, wk @ wd, (emb + bd) @ wk.t(), wv @ wd, wv @ bd + bv, *params[8:])
            folded = tuple(np.ascontiguousarray(t.detach().float().numpy()) for t in parts)
        if key is not None:
            self._folded = (key, folded)
        return folded

    def attend(self, desc: Tensor, types: Tensor, valid: Tensor) -> Tensor:
        """Ego-query multi-head attention over elements: desc [B, E, D] -> context [B, C]."""
        b, e, _ = desc.shape
        heads, c = self.config.heads, self.config.context
        q = self.query(desc[:, 0])
        k = self.key(desc + self.type_embedding(types))
        v = self.value(desc)
        qh = q.view(b, heads, 1, c // heads)
        kh = k.view(b, e, heads, c // heads).transpose(1, 2)
        vh = v.view(b, e, heads, c // heads).transpose(1, 2)
        out = F.scaled_dot_product_attention(
            qh, kh, vh, attn_mask=valid[:, None, None, :], dropout_p=self.config.dropout if self.training else 0.0
        )
        return self.context_norm(q + self.attn_out(out.reshape(b, c)))


def bf16_matmul_supported() -> bool:
    """True when this torch lets oneDNN compute float32 matmuls from bfloat16 inputs
    (`torch.backends.mkldnn.matmul.fp32_precision`, documented from torch 2.9)."""
    matmul = getattr(torch.backends.mkldnn, "matmul", None)
    return torch.backends.mkldnn.is_available() and hasattr(matmul, "fp32_precision")


def fast_bf16_matmul() -> bool:
    """True when this CPU multiplies bfloat16 matrices in hardware (AMX tiles) through oneDNN.
    `_init_amx` is torch's private probe (it asks the kernel for the AMX state): where a torch has
    moved or dropped it, the answer is False and "auto" runs in float32."""
    init_amx = getattr(getattr(torch._C, "_cpu", None), "_init_amx", None)
    return bf16_matmul_supported() and init_amx is not None and bool(init_amx())


@contextlib.contextmanager
def bf16_matmuls() -> Iterator[None]:
    """float32 matmuls computed by oneDNN from bfloat16-rounded inputs, float32 accumulation."""
    before = torch.backends.mkldnn.matmul.fp32_precision
    torch.backends.mkldnn.matmul.fp32_precision = "bf16"
    try:
        yield
    finally:
        torch.backends.mkldnn.matmul.fp32_precision = before


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def describe(model: PlannerNet) -> str:
    """A few lines for people: the config and the parameter count, total and per part."""
    cfg = model.config
    parts = {
        "encoders": [model.ego_encoder, model.agent_encoder, model.map_encoder],
        "gnn": [model.gnn, model.descriptor],
        "attention": [model.type_embedding, model.query, model.key, model.value, model.attn_out, model.context_norm],
        "head": [model.head],
    }
    lines = [
        f"PlannerNet: {count_parameters(model):,} trainable parameters",
        "  "
        + " ".join(f"{k}={v}" for k, v in cfg.to_dict().items()),
    ]
    for name, modules in parts.items():
        lines.append(f"  {name:<10} {sum(count_parameters(m) for m in modules):>10,}")
    return "\n".join(lines)
