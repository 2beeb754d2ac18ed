"""The MTPP network as a plain nn.Module: motion encoder + map encoder -> fusion -> lane classifier and
motion decoder (3 paths). The LightningModule wraps it; export and benchmarks use it directly."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from mtpp.models.decoders import MotionDecoder
from mtpp.models.encoders import MotionEncoder
from mtpp.models.layers import MLP
from mtpp.models.map_encoders import build_map_encoder

DECODINGS = ("ar", "nar")


@dataclass
class ModelOutput:
    paths: torch.Tensor  # (B, K, T, 2) float, frame coordinates (m) relative to the current position
    logits: torch.Tensor  # (B, K) float, -inf where a lane is padded (lane mode)
    probs: torch.Tensor  # (B, K) float, softmax of logits (exactly 0 where padded)


class MTPPNet(nn.Module):
    """All parts of MTPP. Path k of sample b is decoded from memory tokens [fusion(b), cond(b, k)]:
    cond is lane k's encoding (lane mode) or learned mode embedding k (none/map), both projected to
    d_model. The K paths are decoded as one batch of B*K sequences.

    Decoding: NAR with `future` given is one teacher-forced causal pass; otherwise (AR training, all
    inference) the model's own outputs are fed back for future_steps steps, without detaching, through
    the key/value-cached loop (`incremental`, the default; its no-grad eval form is the fast inference loop,
    see MotionDecoder.rollout_cached) or the naive re-run (reference).
    """

    def __init__(self, map_encoder: str = "lane", decoding: str = "ar", d_model: int = 128,
                 encoder_layers: int = 6, decoder_layers: int = 6, heads: int = 8, ff_dim: int = 512,
                 dropout: float = 0.1, fusion_dim: int = 512, map_dim: int = 32, history_features: int = 6,
                 future_steps: int = 12, num_paths: int = 3, lane_points: int = 18, raster_size: int = 64,
                 classifier_dim: int = 256, generator_dim: int = 256, position_scale: float = 10.0,
                 incremental: bool = True) -> None:
        super().__init__()
        if decoding not in DECODINGS:
            raise ValueError(f"decoding must be one of {DECODINGS}, got {decoding!r}")
        self.map_kind, self.decoding, self.incremental = map_encoder, decoding, incremental
        self.future_steps, self.num_paths = future_steps, num_paths
        self.motion_encoder = MotionEncoder(history_features, d_model, encoder_layers, heads, ff_dim, dropout)
        self.map_encoder = build_map_encoder(map_encoder, raster_size, lane_points, num_paths, map_dim)
        self.fusion = nn.Linear(self.motion_encoder.out_dim + self.map_encoder.out_dim, fusion_dim)
        self.classifier = MLP(fusion_dim, classifier_dim, num_paths)
        self.memory_proj = nn.Linear(fusion_dim, d_model)
        if map_encoder == "lane":
            self.cond_proj: nn.Module = nn.Linear(map_dim, d_model)  # lane k's encoding -> token
        else:
            self.cond_proj = nn.Embedding(num_paths, d_model)  # learned mode tokens
        self.decoder = MotionDecoder(d_model, decoder_layers, heads, ff_dim, dropout, generator_dim,
                                     max(64, future_steps + 1), position_scale)

    def forward(self, features: torch.Tensor, lanes: torch.Tensor, lane_mask: torch.Tensor,
                raster: torch.Tensor, future: torch.Tensor | None = None) -> ModelOutput:
        """features (B, H, F), lanes (B, K, P, 2), lane_mask (B, K) bool, raster (B, 1, R, R);
        future (B, T, 2) switches NAR decoding to teacher forcing (ignored by AR)."""
        b, k = features.shape[0], self.num_paths
        motion = self.motion_encoder(features)  # (B, D)
        map_flat, per_lane = self.map_encoder(raster, lanes, lane_mask)  # (B, M), (B, K, map_dim) | None
        fused = self.fusion(torch.cat([motion, map_flat], dim=-1))  # (B, fusion_dim)

        logits = self.classifier(fused)  # (B, K)
        if per_lane is not None:
            # The paper's element-wise product with the lane mask, as -inf logits: probability exactly 0.
            # A sample without any lane (should not happen) keeps all K so softmax stays finite.
            allowed = lane_mask | ~lane_mask.any(dim=-1, keepdim=True)  # (B, K)
            logits = logits.masked_fill(~allowed, float("-inf"))
        probs = logits.softmax(dim=-1)  # (B, K)

        if per_lane is not None:
            cond = self.cond_proj(per_lane)  # (B, K, D)
        else:
            cond = self.cond_proj.weight.unsqueeze(0).expand(b, -1, -1)  # (B, K, D)
        mem = self.memory_proj(fused).unsqueeze(1).expand(-1, k, -1)  # (B, K, D)
        memory = torch.stack([mem, cond], dim=2).flatten(0, 1)  # (B*K, 2, D)

        if self.decoding == "nar" and future is not None:
            fut = future.unsqueeze(1).expand(-1, k, -1, -1).flatten(0, 1)  # (B*K, T, 2)
            paths = self.decoder.teacher_forced(memory, fut)  # (B*K, T, 2)
        elif self.incremental:
            paths = self.decoder.rollout_cached(memory, self.future_steps)  # (B*K, T, 2)
        else:
            paths = self.decoder.rollout_naive(memory, self.future_steps)  # (B*K, T, 2)
        return ModelOutput(paths.view(b, k, -1, 2), logits, probs)
