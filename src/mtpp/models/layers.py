"""Generic blocks: sinusoidal positional encoding, a small MLP, and two key/value-cached steps of
`nn.TransformerDecoderLayer` (its weights and math, one target token at a time): `cached_layer_step`
(autograd and dropout, for AR training) and `LayerRollout` (no-grad inference over a preallocated cache)."""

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


def _attend(
    attn: nn.MultiheadAttention, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, training: bool
) -> torch.Tensor:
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


def cached_layer_step(
    layer: nn.TransformerDecoderLayer,
    x: torch.Tensor,
    cache: list[torch.Tensor],
    memory_kv: tuple[torch.Tensor, torch.Tensor],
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


# ---- the inference step: no autograd, no dropout, few and large ops ----


class LayerRollout:
    """One `nn.TransformerDecoderLayer` set up for one no-grad rollout of `steps` tokens over `memory`:
    its parameters read once (views; the 1/sqrt(head dim) attention scale folded into the query
    projections), the memory's cross-attention keys/values projected once, and a preallocated
    (T, N, 3D) cache that each step's q/k/v projection is written straight into. `step(x, t)` is then
    the layer's eval-mode output at position t under the causal mask (post- and pre-norm alike)."""

    def __init__(self, layer: nn.TransformerDecoderLayer, memory: torch.Tensor, steps: int) -> None:
        sa, ca = layer.self_attn, layer.multihead_attn
        n, s, d = memory.shape
        h = sa.num_heads
        hd, c = d // h, 1.0 / math.sqrt(d // h)
        self.d, self.norm_first, self.activation = d, layer.norm_first, layer.activation
        self.norms = [(m.weight, m.bias, m.eps) for m in (layer.norm1, layer.norm2, layer.norm3)]
        self.qkv_w = torch.cat([sa.in_proj_weight[:d] * c, sa.in_proj_weight[d:]]).t()  # (D, 3D)
        self.qkv_b = torch.cat([sa.in_proj_bias[:d] * c, sa.in_proj_bias[d:]])  # (3D,)
        self.sa_out = (sa.out_proj.weight.t(), sa.out_proj.bias)  # (D, D), (D,)
        self.ca_q = ((ca.in_proj_weight[:d] * c).t(), ca.in_proj_bias[:d] * c)  # (D, D), (D,)
        self.ca_out = (ca.out_proj.weight.t(), ca.out_proj.bias)
        self.ff = (layer.linear1.weight.t(), layer.linear1.bias, layer.linear2.weight.t(), layer.linear2.bias)
        kv = F.linear(memory.transpose(0, 1), ca.in_proj_weight[d:], ca.in_proj_bias[d:])  # (S, N, 2D)
        kv = kv.view(s, n, 2, h, hd)  # (S, N, 2, h, hd)
        self.memory_k, self.memory_v = kv[:, :, 0], kv[:, :, 1]  # (S, N, h, hd) each
        # MTPP's memory is 2 tokens (fused encoding, lane/mode token): keep what `_attend_two` needs
        self.two = (
            (self.memory_k[0] - self.memory_k[1], self.memory_v[1], self.memory_v[0] - self.memory_v[1])
            if s == 2
            else None
        )  # (N, h, hd) each
        self.cache = memory.new_empty(steps, n, 3 * d)  # (T, N, 3D) q, k, v of every step
        self.q = self.cache[:, :, :d].view(steps, n, h, hd)  # (T, N, h, hd) views into the cache
        self.k = self.cache[:, :, d : 2 * d].view(steps, n, h, hd)
        self.v = self.cache[:, :, 2 * d :].view(steps, n, h, hd)

    def step(self, x: torch.Tensor, t: int) -> torch.Tensor:
        """x: (N, D) the input of token t (tokens < t already went through) -> its output (N, D)."""
        d = self.d
        (n1w, n1b, e1), (n2w, n2b, e2), (n3w, n3b, e3) = self.norms

        def self_block(y: torch.Tensor) -> torch.Tensor:
            torch.addmm(self.qkv_b, y, self.qkv_w, out=self.cache[t])  # (N, 3D) q/k/v of token t
            a = _attend_one(self.q[t], self.k[: t + 1], self.v[: t + 1])  # (N, D) over tokens 0..t
            return torch.addmm(self.sa_out[1], a, self.sa_out[0])  # (N, D)

        def cross_block(y: torch.Tensor) -> torch.Tensor:
            q = torch.addmm(self.ca_q[1], y, self.ca_q[0]).view(self.memory_k.shape[1:])  # (N, h, hd)
            a = _attend_two(q, *self.two) if self.two else _attend_one(q, self.memory_k, self.memory_v)  # (N, D)
            return torch.addmm(self.ca_out[1], a, self.ca_out[0])

        def ff_block(y: torch.Tensor) -> torch.Tensor:
            w1, b1, w2, b2 = self.ff
            return torch.addmm(b2, self.activation(torch.addmm(b1, y, w1)), w2)  # (N, D)

        if self.norm_first:
            x = x + self_block(torch.layer_norm(x, (d,), n1w, n1b, e1))
            x = x + cross_block(torch.layer_norm(x, (d,), n2w, n2b, e2))
            return x + ff_block(torch.layer_norm(x, (d,), n3w, n3b, e3))
        x = torch.layer_norm(x + self_block(x), (d,), n1w, n1b, e1)
        x = torch.layer_norm(x + cross_block(x), (d,), n2w, n2b, e2)
        return torch.layer_norm(x + ff_block(x), (d,), n3w, n3b, e3)


def _attend_one(q: torch.Tensor, keys: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """One pre-scaled query per sequence and head over L keys: q (N, h, hd), keys/values (L, N, h, hd)
    -> (N, h*hd). Elementwise products and sums: for a single query on CPU as fast as SDPA at batch 1 and
    faster at batch 256 (SDPA's kernel is tuned for long queries), with no head-major copy of the cache."""
    p = (keys * q).sum(-1, keepdim=True).softmax(0)  # (L, N, h, 1) attention weights over the L keys
    return (p * values).sum(0).view(q.shape[0], -1)  # (N, D)


def _attend_two(q: torch.Tensor, k_diff: torch.Tensor, v1: torch.Tensor, v_diff: torch.Tensor) -> torch.Tensor:
    """`_attend_one` over exactly two keys: softmax([s0, s1]) = [sigmoid(s0 - s1), 1 - sigmoid(s0 - s1)], so
    out = v1 + sigmoid(q.(k0 - k1)) (v0 - v1). q, k_diff = k0 - k1, v1, v_diff = v0 - v1: (N, h, hd) -> (N, h*hd)."""
    p0 = (k_diff * q).sum(-1, keepdim=True).sigmoid()  # (N, h, 1) weight of key 0
    return torch.addcmul(v1, p0, v_diff).view(q.shape[0], -1)  # (N, D)
