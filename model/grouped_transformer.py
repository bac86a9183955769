"""Transformer decoders with G independent weight sets run as one batched computation.

LAW has one view decoder per camera. Run one after another, six decoders of a 64-dim model
are some hundred tiny matmuls and elementwise ops per step, each paying its dispatch and
autograd overhead; here every weight carries a leading group axis and each layer is a
handful of batched matmuls (torch.baddbmm) over all groups at once. With G = 1 it is an
ordinary decoder (D_wp and F_WM use it so that every decoder runs the same code).

The layer is torch.nn.TransformerDecoderLayer's post-norm layer (norm_first=False, ReLU,
dropout on the attention weights and after each sub-layer, no final norm), with the same
initial distributions: xavier-uniform Q/K/V, zero attention biases, Linear's default
elsewhere. Unlike torch.nn.TransformerDecoder, which deep-copies one layer, every layer and
group draws its own initial weights. Attention is F.scaled_dot_product_attention.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class GroupedLinear(nn.Module):
    """G Linear layers: x [G, ..., in] -> [G, ..., out], each group with its own weight."""

    def __init__(self, groups: int, in_features: int, out_features: int, *, xavier: bool = False, zero_bias: bool = False):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(groups, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(groups, 1, out_features))
        for g in range(groups):
            # nn.Linear's own initialisation, per group (weights stored transposed for baddbmm).
            w = torch.empty(out_features, in_features)
            if xavier:
                nn.init.xavier_uniform_(w)
            else:
                nn.init.kaiming_uniform_(w, a=math.sqrt(5))
            self.weight.data[g] = w.t()
        if zero_bias:
            nn.init.zeros_(self.bias)
        else:
            nn.init.uniform_(self.bias, -1 / math.sqrt(in_features), 1 / math.sqrt(in_features))

    def forward(self, x: Tensor) -> Tensor:
        shape = x.shape
        out = torch.baddbmm(self.bias, x.reshape(shape[0], -1, shape[-1]), self.weight)
        return out.view(*shape[:-1], out.shape[-1])


class GroupedLayerNorm(nn.Module):
    """LayerNorm over the last axis with a per-group affine transform."""

    def __init__(self, groups: int, dim: int, eps: float = 1e-5):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(groups, 1, 1, dim))
        self.bias = nn.Parameter(torch.zeros(groups, 1, 1, dim))
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:
        # x [G, B, T, D]
        return torch.addcmul(self.bias, F.layer_norm(x, x.shape[-1:], eps=self.eps), self.weight)


class GroupedAttention(nn.Module):
    """Multi-head attention per group: queries [G, B, Tq, D] over keys/values [G, B, Tk, D]."""

    def __init__(self, groups: int, dim: int, heads: int, dropout: float, *, self_attention: bool):
        super().__init__()
        if dim % heads:
            raise ValueError(f"latent_dim {dim} is not divisible by heads {heads}")
        self.heads, self.dropout, self.self_attention = heads, dropout, self_attention
        if self_attention:
            self.qkv = GroupedLinear(groups, dim, 3 * dim, xavier=True, zero_bias=True)
        else:
            self.q = GroupedLinear(groups, dim, dim, xavier=True, zero_bias=True)
            self.kv = GroupedLinear(groups, dim, 2 * dim, xavier=True, zero_bias=True)
        self.out = GroupedLinear(groups, dim, dim, zero_bias=True)

    def _heads(self, x: Tensor) -> Tensor:
        g, b, t, d = x.shape
        return x.reshape(g * b, t, self.heads, d // self.heads).transpose(1, 2)

    def forward(self, x: Tensor, memory: Tensor | None = None) -> Tensor:
        g, b, t, d = x.shape
        if self.self_attention:
            q, k, v = self.qkv(x).split(d, dim=-1)
        else:
            q = self.q(x)
            k, v = self.kv(memory).split(d, dim=-1)
        out = F.scaled_dot_product_attention(
            self._heads(q), self._heads(k), self._heads(v), dropout_p=self.dropout if self.training else 0.0
        )
        return self.out(out.transpose(1, 2).reshape(g, b, t, d))


class GroupedDecoderLayer(nn.Module):
    """Post-norm decoder layer: self-attention, cross-attention over memory, ReLU feed-forward."""

    def __init__(self, groups: int, dim: int, heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.self_attn = GroupedAttention(groups, dim, heads, dropout, self_attention=True)
        self.cross_attn = GroupedAttention(groups, dim, heads, dropout, self_attention=False)
        self.linear1 = GroupedLinear(groups, dim, ffn_dim)
        self.linear2 = GroupedLinear(groups, ffn_dim, dim)
        self.norm1, self.norm2, self.norm3 = (GroupedLayerNorm(groups, dim) for _ in range(3))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, memory: Tensor) -> Tensor:
        x = self.norm1(x + self.drop(self.self_attn(x)))
        x = self.norm2(x + self.drop(self.cross_attn(x, memory)))
        return self.norm3(x + self.drop(self.linear2(self.drop(F.relu(self.linear1(x))))))


class GroupedDecoder(nn.Module):
    """A stack of decoder layers: target [G, B, Tq, D], memory [G, B, Tk, D] -> [G, B, Tq, D]."""

    def __init__(self, groups: int, layers: int, dim: int, heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.groups = groups
        self.layers = nn.ModuleList(GroupedDecoderLayer(groups, dim, heads, ffn_dim, dropout) for _ in range(layers))

    def forward(self, target: Tensor, memory: Tensor) -> Tensor:
        for layer in self.layers:
            target = layer(target, memory)
        return target
