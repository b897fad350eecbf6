"""The local GNN's learned-edge reading (ModelConfig.gnn = "learned_edges").

The paper's GNN over an element's points "does not rely on a pre-defined graph ... learns the weights of
the edges". Here every element is a complete graph over its valid points and each edge's weight is
learned from its two ends: per layer, with node features h [B, E, L, Fin],

    a_ij = softmax over the element's valid points j of q_i . k_j / sqrt(W),  q = W_q h + b_q, k = W_k h + b_k
    m_i  = sum_j a_ij v_j,  v = W_v h + b_v                   (the message along the learned edges)
    h_i' = ReLU(LayerNorm(W_n h_i + b + m_i))                  [B, E, L, W], W = hidden / 2

so the point i attends over its element's points as the ego attends over the elements. The first layer
sees each point's encoding plus the sinusoidal embedding of its index, so the weights may depend on the
points' order. The element's descriptor is the `readout` (sum, max or mean) over the last layer's valid
nodes: `readout` is the final readout only, as in the VectorNet-style pooling GNN (`gnn = "pool"`),
whose layers pass the element pooled with ModelConfig.aggregate as their message.

Without the positional embedding a layer is permutation-equivariant over an element's points and the
readout permutation-invariant. Padding: a point outside `mask` is no edge's end (its key is masked out),
its node is 0 and the readout skips it; an element without valid points has no edges and reads 0.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class LearnedEdgeLayer(nn.Module):
    """One layer of the module docstring: [B, E, L, Fin] nodes -> [B, E, L, W] nodes.

    The node map and the query, key and value maps are one linear layer (rows in that order, each with
    its bias), so a layer reads its input in one matmul; the attention is torch's fused kernel with the
    elements as its heads."""

    def __init__(self, in_features: int, width: int):
        super().__init__()
        self.linear = nn.Linear(in_features, 4 * width)
        self.norm = nn.LayerNorm(width)
        self.width = width

    def forward(self, x: Tensor, mask: Tensor, keys: Tensor | None = None) -> Tensor:
        """x [B, E, L, Fin] (finite), mask [B, E, L] bool -> nodes [B, E, L, W], 0 at invalid points.
        keys: `edge_ends(mask)` where the caller has it."""
        node, q, k, v = self.linear(x).split(self.width, dim=-1)
        keys = edge_ends(mask) if keys is None else keys
        message = F.scaled_dot_product_attention(q, k, v, attn_mask=keys)
        h = F.relu(self.norm(node + message))
        return torch.where(mask.unsqueeze(-1), h, torch.zeros((), dtype=h.dtype, device=h.device))


def edge_ends(mask: Tensor) -> Tensor:
    """[B, E, 1, L] bool: the points an edge may end at, the element's valid points. An element without
    valid points keeps all its points, so no softmax row is empty (its nodes are set to 0)."""
    return (mask | ~mask.any(dim=-1, keepdim=True)).unsqueeze(-2)


def edge_weights(layer: LearnedEdgeLayer, x: Tensor, mask: Tensor) -> Tensor:
    """The layer's learned edge weights a_ij [B, E, L, L] (rows sum to 1 over valid j), for inspection."""
    _, q, k, _ = layer.linear(x).split(layer.width, dim=-1)
    scores = torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(layer.width))
    return torch.softmax(scores.masked_fill(~edge_ends(mask), float("-inf")), dim=-1)


def learned_edge_nodes(layers: nn.ModuleList, x: Tensor, mask: Tensor) -> Tensor:
    """Run the layers over x [B, E, L, D] (mask [B, E, L]): the last layer's nodes [B, E, L, W], 0 at
    invalid points (read out by `network.pool_points`)."""
    h = torch.where(mask.unsqueeze(-1), x, torch.zeros((), dtype=x.dtype, device=x.device))
    keys = edge_ends(mask)
    for layer in layers:
        h = layer(h, mask, keys)
    return h
