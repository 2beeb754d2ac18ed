"""The motion decoder and trajectory generator: a Transformer decoder over the path so far, with
teacher forcing (NAR training), a naive rollout (reference) and a key/value-cached rollout (default; under
no-grad eval it runs `LayerRollout` over a preallocated cache, otherwise the autograd/dropout-aware step).

The target input is the path relative to the current position, starting from a zero start token:
step t's input is the position at step t-1 (ground truth under teacher forcing, the model's own output
in a rollout), and step t's output is the absolute (frame) position at step t. A causal mask is used
throughout, so a rollout re-running the growing target and the cached rollout compute the same thing.
Positions enter the embedding divided by `position_scale` (m) and the generator's output is multiplied
by it, so the network works with O(1) numbers while paths span tens of metres.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mtpp.models.layers import MLP, LayerRollout, PositionalEncoding, cached_layer_step, causal_mask, project_memory


class MotionDecoder(nn.Module):
    """Transformer decoder (post-norm, as nn.TransformerDecoderLayer) + MLP generator d_model -> 256 -> 2."""

    def __init__(
        self,
        d_model: int = 128,
        layers: int = 6,
        heads: int = 8,
        ff_dim: int = 512,
        dropout: float = 0.1,
        generator_dim: int = 256,
        max_len: int = 64,
        position_scale: float = 10.0,
    ) -> None:
        super().__init__()
        self.position_scale = position_scale
        self.embed = nn.Linear(2, d_model)
        self.pos = PositionalEncoding(d_model, max_len)
        layer = nn.TransformerDecoderLayer(d_model, heads, ff_dim, dropout, batch_first=True)
        self.decoder = nn.TransformerDecoder(layer, layers)
        self.generator = MLP(d_model, generator_dim, 2)

    def teacher_forced(self, memory: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
        """One causal pass over the ground truth shifted right. memory: (N, S, D), future: (N, T, 2)."""
        tgt = torch.cat([future.new_zeros(future.shape[0], 1, 2), future[:, :-1]], dim=1)  # (N, T, 2)
        return self._run(tgt, memory)  # (N, T, 2)

    def _run(self, tgt: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        x = self.pos(self.embed(tgt / self.position_scale))  # (N, t, D)
        mask = causal_mask(tgt.shape[1], tgt.device)  # (t, t)
        return self.generator(self.decoder(x, memory, tgt_mask=mask)) * self.position_scale  # (N, t, 2)

    def rollout_naive(self, memory: torch.Tensor, steps: int) -> torch.Tensor:
        """Reference auto-regression: re-run the whole growing target at every step (O(T^2) work)."""
        tgt = memory.new_zeros(memory.shape[0], 1, 2)  # (N, 1, 2) the start token
        for _ in range(steps):
            nxt = self._run(tgt, memory)[:, -1:]  # (N, 1, 2)
            tgt = torch.cat([tgt, nxt], dim=1)  # (N, t+1, 2)
        return tgt[:, 1:]  # (N, T, 2)

    def rollout_cached(self, memory: torch.Tensor, steps: int) -> torch.Tensor:
        """Incremental auto-regression: each layer caches its self-attention keys/values of earlier
        steps and the cross-attention keys/values of the memory, so each step runs one token. Inference
        (eval, no grad) takes the fast loop; training (dropout, gradients through the fed-back outputs)
        the step-by-step one."""
        if self.training or torch.is_grad_enabled():
            return self._rollout_autograd(memory, steps)
        return self._rollout_fast(memory, steps)

    def _rollout_autograd(self, memory: torch.Tensor, steps: int) -> torch.Tensor:
        layers = self.decoder.layers
        memory_kv = [project_memory(layer.multihead_attn, memory) for layer in layers]
        caches: list[list[torch.Tensor]] = [[] for _ in layers]
        token = memory.new_zeros(memory.shape[0], 1, 2)  # (N, 1, 2) the start token
        outputs = []
        for t in range(steps):
            x = self.pos(self.embed(token / self.position_scale), start=t)  # (N, 1, D)
            for i, layer in enumerate(layers):
                x, caches[i] = cached_layer_step(layer, x, caches[i], memory_kv[i])  # (N, 1, D)
            token = self.generator(x) * self.position_scale  # (N, 1, 2)
            outputs.append(token)
        return torch.cat(outputs, dim=1)  # (N, T, 2)

    def _rollout_fast(self, memory: torch.Tensor, steps: int) -> torch.Tensor:
        """`_rollout_autograd` in eval mode with the small ops folded away: the position scale and encoding
        go into the embedding's weight and bias, the scale into the generator's output layer, and each
        layer runs as a `LayerRollout` (memory keys/values projected once, a preallocated q/k/v cache).
        Equal to the naive rollout up to float rounding."""
        layers = [LayerRollout(layer, memory, steps) for layer in self.decoder.layers]
        s, g = self.position_scale, self.generator
        embed_w, embed_b = (self.embed.weight / s).t(), self.embed.bias + self.pos.pe[:steps]  # (2, D), (T, D)
        out_w, out_b = (g.fc2.weight * s).t(), g.fc2.bias * s  # (G, 2), (2,)
        token = memory.new_zeros(memory.shape[0], 2)  # (N, 2) the start token
        outputs = []
        for t in range(steps):
            x = torch.addmm(embed_b[t], token, embed_w)  # (N, D) embedding + positional encoding of step t
            for layer in layers:
                x = layer.step(x, t)  # (N, D)
            token = torch.addmm(out_b, F.relu(F.linear(x, g.fc1.weight, g.fc1.bias)), out_w)  # (N, 2)
            outputs.append(token)
        return torch.stack(outputs, dim=1)  # (N, T, 2)
