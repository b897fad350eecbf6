"""The local GNN's learned-edge reading (ModelConfig.gnn = "learned_edges").

The paper's GNN over an element's points "does not rely on a pre-defined graph ... learns the weights of
the edges". Here every element is a complete graph over its valid points and each edge's weight is
learned from its two ends: per layer, with node features h [B, E, L, Fin],

    a_ij = softmax over the element's valid points j of (W_q h_i) . (W_k h_j) / sqrt(W)
    m_i  = sum_j a_ij W_v h_j                                  (the message along the learned edges)
    h_i' = ReLU(LayerNorm(W_n h_i + m_i + b))                  [B, E, L, W], W = hidden / 2

so the point i attends over its element's points as the ego attends over the elements. The first layer
sees each point's encoding plus the sinusoidal embedding of its index, so the weights may depend on the
points' order. The element's descriptor is the `readout` (sum, max or mean) over the last layer's valid
nodes: `readout` is the final readout only. (In the VectorNet-style pooling GNN, `gnn = "pool"`, the
readout is also each layer's aggregate: there the pooled aggregate is the message.)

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
    """One layer of the module docstring: [B, E, L, Fin] nodes -> [B, E, L, W] nodes."""

    def __init__(self, in_features: int, width: int):
        super().__init__()
        self.node = nn.Linear(in_features, width)
        # One linear map for the query, key and value (side by side), so a layer's inputs are read once.
        self.qkv = nn.Linear(in_features, 3 * width, bias=False)
        self.norm = nn.LayerNorm(width)
        self.width = width

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        """x [B, E, L, Fin] (finite), mask [B, E, L] bool -> nodes [B, E, L, W], 0 at invalid points."""
        q, k, v = self.qkv(x).split(self.width, dim=-1)
        scores = torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(self.width))  # [B, E, L, L]
        # Edges end only at valid points; an element without valid points keeps all its keys, so no
        # softmax row is empty (its nodes are set to 0 below).
        keys = mask | ~mask.any(dim=-1, keepdim=True)
        scores = scores.masked_fill(~keys.unsqueeze(-2), float("-inf"))
        message = torch.matmul(torch.softmax(scores, dim=-1), v)
        h = F.relu(self.norm(self.node(x) + message))
        return torch.where(mask.unsqueeze(-1), h, torch.zeros((), dtype=h.dtype, device=h.device))


def edge_weights(layer: LearnedEdgeLayer, x: Tensor, mask: Tensor) -> Tensor:
    """The layer's learned edge weights a_ij [B, E, L, L] (rows sum to 1 over valid j), for inspection."""
    q, k, _ = layer.qkv(x).split(layer.width, dim=-1)
    scores = torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(layer.width))
    keys = mask | ~mask.any(dim=-1, keepdim=True)
    return torch.softmax(scores.masked_fill(~keys.unsqueeze(-2), float("-inf")), dim=-1)


def learned_edge_nodes(layers: nn.ModuleList, x: Tensor, mask: Tensor) -> Tensor:
    """Run the layers over x [B, E, L, D] (mask [B, E, L]): the last layer's nodes [B, E, L, W], 0 at
    invalid points (read out by `network.pool_points`)."""
    h = torch.where(mask.unsqueeze(-1), x, torch.zeros((), dtype=x.dtype, device=x.device))
    for layer in layers:
        h = layer(h, mask)
    return h
