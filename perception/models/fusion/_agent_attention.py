"""V2X-ViT's heterogeneous multi-agent self-attention (HMSA, OpenCOOD's HGTCavAttention).

At every BEV cell the vehicles attend to each other. Each agent type (0 vehicle, 1 infrastructure) has its own
query, key, value and output projections, and each ordered pair of types (i, j) its own per-head bilinear
attention matrix W_att and message matrix W_msg:

    score_ij = q_i^T W_att[t_i, t_j] k_j / sqrt(d),   out_i = sum_j softmax_j(score_ij) W_msg[t_i, t_j]^T v_j.

Keys of (agent, cell) pairs outside ``valid`` are masked; a query with no valid key gives 0. The relation
matrices are folded into the key and value projections, one set per query type present, so the work is that
of a plain attention when all agents share a type.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["HeterogeneousAgentAttention"]


class HeterogeneousAgentAttention(nn.Module):
    """HMSA on (B, L, H, W, C) maps, typed by ``types`` (B, L) long."""

    def __init__(self, dim: int, heads: int, dim_head: int, dropout: float, num_types: int = 2):
        super().__init__()
        inner = heads * dim_head
        self.heads, self.dim_head, self.num_types = heads, dim_head, num_types
        # per type: Linear(dim, inner) for q, k and v (stacked) and Linear(inner, dim) for the output
        self.qkv_weight = nn.Parameter(torch.empty(num_types, 3 * inner, dim))
        self.qkv_bias = nn.Parameter(torch.empty(num_types, 3 * inner))
        self.out_weight = nn.Parameter(torch.empty(num_types, dim, inner))
        self.out_bias = nn.Parameter(torch.empty(num_types, dim))
        self.relation_att = nn.Parameter(torch.empty(num_types * num_types, heads, dim_head, dim_head))
        self.relation_msg = nn.Parameter(torch.empty(num_types * num_types, heads, dim_head, dim_head))
        self.dropout = nn.Dropout(dropout)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """nn.Linear's default initialisation per type; Xavier-uniform relation matrices (as OpenCOOD)."""
        for weight, bias in ((self.qkv_weight, self.qkv_bias), (self.out_weight, self.out_bias)):
            bound = 1.0 / math.sqrt(weight.shape[-1])
            for t in range(self.num_types):
                nn.init.kaiming_uniform_(weight[t], a=math.sqrt(5))
            nn.init.uniform_(bias, -bound, bound)
        for relation in (self.relation_att, self.relation_msg):
            # OpenCOOD applies xavier_uniform to the 4-D tensor: fan_in = heads * d * d, fan_out = R * d * d
            nn.init.xavier_uniform_(relation)

    def forward(self, x: torch.Tensor, valid: torch.Tensor, types: torch.Tensor) -> torch.Tensor:
        """x (B, L, H, W, C), valid (B, L, H, W) bool, types (B, L) long -> (B, L, H, W, C)."""
        b, n, h, w, c = x.shape
        m, d = self.heads, self.dim_head
        query_types = sorted(set(types.flatten().tolist()))
        weight, bias = self._projections(types, query_types)  # (B, L, (1 + 2 P) M d, C), (B, L, (1 + 2 P) M d)
        projected = torch.baddbmm(bias.flatten(0, 1)[:, None], x.reshape(b * n, h * w, c),
                                  weight.flatten(0, 1).transpose(1, 2))
        # (1 + 2 P, B, HW, M, L, d): the queries, then keys and values as seen by each present query type
        parts = projected.view(b, n, h * w, -1, m, d).permute(3, 0, 2, 4, 1, 5)
        queries, keys, values = parts[0], parts[1:1 + len(query_types)], parts[1 + len(query_types):]
        key_valid = valid.reshape(b, n, h * w).transpose(1, 2)[:, :, None, None, :]  # (B, HW, 1, 1, L_j)
        anyone = key_valid.any(dim=-1, keepdim=True)  # cells where some agent is valid
        mixed = None
        for index, query_type in enumerate(query_types):  # one or two passes: vehicle and infrastructure queries
            scores = (queries @ keys[index].transpose(-1, -2)) / math.sqrt(d)  # (B, HW, M, L_i, L_j)
            attention = torch.softmax(scores.masked_fill(~key_valid, float("-inf")), dim=-1)
            attention = attention.masked_fill(~anyone, 0.0)
            out = attention @ values[index]  # (B, HW, M, L_i, d)
            if mixed is None:
                mixed = out
            else:
                mixed = torch.where((types == query_type)[:, None, None, :, None], out, mixed)
        mixed = mixed.permute(0, 3, 1, 2, 4).reshape(b * n, h * w, m * d)
        out = torch.baddbmm(self.out_bias[types].flatten(0, 1)[:, None], mixed,
                            self.out_weight[types].flatten(0, 1).transpose(1, 2))
        return self.dropout(out.view(b, n, h, w, c))

    def _projections(self, types: torch.Tensor, query_types: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Per agent (B, L), the weight (O, C) and bias (O,) of one linear map giving its query and, for every
        present query type a, its key W_att[a, t] k and value W_msg[a, t]^T v with the relation folded in."""
        m, d, t = self.heads, self.dim_head, self.num_types
        q_weight, k_weight, v_weight = self.qkv_weight.view(t, 3, m, d, -1).unbind(1)  # (T, M, d, C) each
        q_bias, k_bias, v_bias = self.qkv_bias.view(t, 3, m, d).unbind(1)  # (T, M, d) each
        relation = torch.tensor(query_types, device=types.device)[:, None] * t + torch.arange(t, device=types.device)
        att, msg = self.relation_att[relation], self.relation_msg[relation]  # (P, T, M, d, d)
        weight = torch.cat([q_weight[None], torch.einsum("atmxy,tmyc->atmxc", att, k_weight),
                            torch.einsum("atmyx,tmyc->atmxc", msg, v_weight)])  # (1 + 2 P, T, M, d, C)
        bias = torch.cat([q_bias[None], torch.einsum("atmxy,tmy->atmx", att, k_bias),
                          torch.einsum("atmyx,tmy->atmx", msg, v_bias)])  # (1 + 2 P, T, M, d)
        weight = weight.permute(1, 0, 2, 3, 4).reshape(t, -1, weight.shape[-1])
        bias = bias.permute(1, 0, 2, 3).reshape(t, -1)
        return weight[types], bias[types]
