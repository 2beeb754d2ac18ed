"""The motion encoder: a Transformer encoder over the agent's per-step history features."""

from __future__ import annotations

import torch
from torch import nn

from mtpp.models.layers import PositionalEncoding


class MotionEncoder(nn.Module):
    """Linear embedding (not a lookup table, as the paper notes) + sinusoidal PE + Transformer encoder.

    Pooling: the output token of the current (last) step summarises the history; with a bidirectional
    encoder it has attended to every earlier step.
    """

    def __init__(
        self,
        in_features: int = 6,
        d_model: int = 128,
        layers: int = 6,
        heads: int = 8,
        ff_dim: int = 512,
        dropout: float = 0.1,
        max_len: int = 64,
    ) -> None:
        super().__init__()
        self.out_dim = d_model
        self.embed = nn.Linear(in_features, d_model)
        self.pos = PositionalEncoding(d_model, max_len)
        layer = nn.TransformerEncoderLayer(d_model, heads, ff_dim, dropout, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        # features: (B, H, F), oldest first, current step last
        x = self.pos(self.embed(features))  # (B, H, D)
        x = self.encoder(x)  # (B, H, D)
        return x[:, -1]  # (B, D) the current-step token
