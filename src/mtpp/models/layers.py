"""Generic blocks: sinusoidal positional encoding, a small MLP, and a key/value-cached step of
`nn.TransformerDecoderLayer` (the same weights and math, one target token at a time)."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class PositionalEncoding(nn.Module):
    """Adds the fixed sinusoidal encoding of Vaswani et al. to a (B, T, D) sequence."""

    def __init__(self, d_model: int, max_len: int = 64) -> None:
        super().__init__()
        position = torch.arange(max_len).unsqueeze(1)  # (L, 1)
        div = torch.exp(torch.arange(0, d_model, 2) * (-math.log(10000.0) / d_model))  # (D/2,)
        pe = torch.zeros(max_len, d_model)
        pe[:, 0::2] = torch.sin(position * div)
        pe[:, 1::2] = torch.cos(position * div)[:, : d_model // 2]
        self.register_buffer("pe", pe, persistent=False)  # (L, D)

    def forward(self, x: torch.Tensor, start: int = 0) -> torch.Tensor:
        # x: (B, T, D); `start` is the position of x[:, 0] (for step-by-step decoding)
        return x + self.pe[start : start + x.shape[1]]


class MLP(nn.Module):
    """Linear -> ReLU -> Linear: the paper's 2-layer heads ({256, 3} classifier, {256, 2} generator)."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.relu(self.fc1(x)))


def causal_mask(steps: int, device: torch.device) -> torch.Tensor:
    """(T, T) bool mask, True where attention is forbidden (a later step)."""
    return torch.ones(steps, steps, dtype=torch.bool, device=device).triu(1)


def _heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    b, t, d = x.shape
    return x.view(b, t, heads, d // heads).transpose(1, 2)  # (B, h, T, hd)


def _merge(x: torch.Tensor) -> torch.Tensor:
    b, h, t, hd = x.shape
    return x.transpose(1, 2).reshape(b, t, h * hd)  # (B, T, D)


def _attend(attn: nn.MultiheadAttention, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
            training: bool) -> torch.Tensor:
    """q: (B, h, 1, hd) projected query; k, v: (B, h, S, hd) projected keys/values -> (B, 1, D)."""
    out = F.scaled_dot_product_attention(q, k, v, dropout_p=attn.dropout if training else 0.0)
    return attn.out_proj(_merge(out))


def project_memory(attn: nn.MultiheadAttention, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-attention keys and values of the memory (B, S, D), computed once per rollout."""
    d = memory.shape[-1]
    w, b = attn.in_proj_weight, attn.in_proj_bias
    k = F.linear(memory, w[d : 2 * d], b[d : 2 * d])
    v = F.linear(memory, w[2 * d :], b[2 * d :])
    return _heads(k, attn.num_heads), _heads(v, attn.num_heads)  # (B, h, S, hd) each


def cached_layer_step(layer: nn.TransformerDecoderLayer, x: torch.Tensor,
                      cache: list[torch.Tensor], memory_kv: tuple[torch.Tensor, torch.Tensor]
                      ) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """One new target token through `layer`, reusing the keys/values of the earlier tokens.

    x: (B, 1, D) the newest token's input to this layer; cache: [] or [K, V] each (B, h, t, hd) of the
    earlier tokens; memory_kv from `project_memory`. Returns the token's output (B, 1, D) and the
    grown cache. Matches `layer(tgt, memory, tgt_mask=causal)` at the last position (post- and
    pre-norm alike); dropout is applied at the same places when `layer.training`.
    """
    sa, ca, training = layer.self_attn, layer.multihead_attn, layer.training
    d, h = x.shape[-1], sa.num_heads

    def drop(y: torch.Tensor, dropout: nn.Module) -> torch.Tensor:
        return dropout(y) if training else y  # skip the identity module call in eval

    def self_block(y: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        q, k, v = F.linear(y, sa.in_proj_weight, sa.in_proj_bias).split(d, dim=-1)  # (B, 1, D) each
        k, v = _heads(k, h), _heads(v, h)  # (B, h, 1, hd)
        if cache:
            k, v = torch.cat([cache[0], k], dim=2), torch.cat([cache[1], v], dim=2)  # (B, h, t+1, hd)
        return drop(_attend(sa, _heads(q, h), k, v, training), layer.dropout1), [k, v]

    def cross_block(y: torch.Tensor) -> torch.Tensor:
        q = F.linear(y, ca.in_proj_weight[:d], ca.in_proj_bias[:d])  # (B, 1, D)
        return drop(_attend(ca, _heads(q, h), memory_kv[0], memory_kv[1], training), layer.dropout2)

    def ff_block(y: torch.Tensor) -> torch.Tensor:
        return drop(layer.linear2(drop(layer.activation(layer.linear1(y)), layer.dropout)), layer.dropout3)

    if layer.norm_first:
        s, new_cache = self_block(layer.norm1(x))
        x = x + s
        x = x + cross_block(layer.norm2(x))
        x = x + ff_block(layer.norm3(x))
    else:
        s, new_cache = self_block(x)
        x = layer.norm1(x + s)
        x = layer.norm2(x + cross_block(x))
        x = layer.norm3(x + ff_block(x))
    return x, new_cache
