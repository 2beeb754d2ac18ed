"""The MTPP network as a plain nn.Module: motion encoder + map encoder -> fusion -> lane classifier and
motion decoder (3 paths). The LightningModule wraps it; export and benchmarks use it directly."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor, nn

from mtpp.data.batch import HISTORY_FEATURES, NUM_LANES
from mtpp.errors import SettingError
from mtpp.models.decoders import MotionDecoder
from mtpp.models.encoders import MotionEncoder
from mtpp.models.layers import MLP
from mtpp.models.map_encoders import MAP_ENCODERS, build_map_encoder
from mtpp.models.residual import PRIOR, PRIOR_POWER, CVResidual, upgrade_state_dict
from mtpp.rules import check_fields, integer, number, one_of, positive, setting


@dataclass(frozen=True)
class NetConfig:
    """Every size and switch of MTPPNet (conf/model/_mtpp.yaml sets the same keys, with units), with its rule."""

    map_encoder: str = setting("lane", MAP_ENCODERS)  # none | map | lane: which map input conditions the paths
    decoding: str = setting("ar", one_of("ar", "nar"))  # ar | nar: own outputs fed back in training, or teacher forcing
    d_model: int = setting(128, integer(1))  # Transformer width
    encoder_layers: int = setting(6, integer(1))  # motion encoder layers (paper: 6)
    decoder_layers: int = setting(6, integer(1))  # motion decoder layers (paper: 6)
    heads: int = setting(8, integer(1))  # attention heads per layer (paper: 8)
    ff_dim: int = setting(512, integer(1))  # feed-forward hidden size per layer (paper: 512)
    dropout: float = setting(0.1, number(0, 0.99))  # dropout probability in the Transformer layers
    fusion_dim: int = setting(512, integer(1))  # fusion linear layer output size (paper: 512)
    map_dim: int = setting(32, integer(1))  # map/lane encoder FC output size (paper: 32), per lane in lane mode
    history_features: int = setting(6, integer(1))  # per-step history features (mtpp.data.batch.HISTORY_FEATURES)
    future_steps: int = setting(12, integer(1))  # predicted steps: 6 s at 2 Hz (= data.process.future_steps)
    num_paths: int = setting(3, integer(1))  # predicted paths: one per candidate lane, or learned modes
    lane_points: int = setting(18, integer(2))  # centreline points per lane (= data.process.points_ahead + 1)
    # raster side in cells (= data.process.raster_size; map_encoder=map only)
    raster_size: int = setting(64, integer(0))
    classifier_dim: int = setting(256, integer(1))  # lane classifier hidden size (paper: MLP {256, 3})
    generator_dim: int = setting(256, integer(1))  # trajectory generator hidden size (paper: MLP {256, 2})
    # m; decoder positions are divided by it on input, outputs multiplied
    position_scale: float = setting(10.0, positive())
    incremental: bool = True  # key/value-cached rollout (False: the naive re-run, reference)
    # none (paper: the decoder outputs positions) | cv: offsets from constant velocity, x (t+1)/T
    prior: str = setting("none", PRIOR)
    prior_gate: float = (
        0.0  # m per step; prior=cv: offsets x min(1, last step / prior_gate), a standing car stays (0: off)
    )
    # prior=cv: the offsets grow as ((t+1)/T)^power (2: as a constant acceleration's)
    prior_power: float = setting(1.0, PRIOR_POWER)
    offset_scale: bool = (
        False  # prior=cv: a learned factor per future step on the offsets (starts at 1, see models.residual)
    )
    offset_bands: tuple[float, ...] = ()  # m/s; offset_scale/offset_ridge: speed edges of bands of their own
    offset_ridge: bool = False  # prior=cv: a linear correction of the offsets per step and band (models.residual)
    lane_prior: bool = False  # offset_scale: a band's factors may shrink toward LANE_CV, not CV (models.residual)

    def __post_init__(self) -> None:
        check_fields(self, "model.", SettingError)


NET_KEYS = tuple(f.name for f in fields(NetConfig))


def shared_size_errors(model, process) -> list[str]:
    """The sizes the model shares with the data, as one message per mismatch: `model` holds the model keys
    (lane_points, future_steps, raster_size, history_features, num_paths, map_encoder), `process` the
    data.process keys. conf/model/_mtpp.yaml interpolates all but lane_points and history_features."""
    out = []
    points = process.get("points_ahead", 17) + 1
    if model.get("lane_points", points) != points:
        out.append(
            f"model.lane_points={model['lane_points']} but data.process.points_ahead="
            f"{process.get('points_ahead', 17)} gives {points} points per lane; make them agree"
        )
    steps = process.get("future_steps", 12)
    if model.get("future_steps", steps) != steps:
        out.append(
            f"model.future_steps={model['future_steps']} but data.process.future_steps={steps}; make them "
            f"agree (conf/model/_mtpp.yaml interpolates it)"
        )
    raster = process.get("raster_size", 64)
    if model.get("map_encoder") == "map" and raster <= 0:
        out.append("model=map needs a drivable-area raster: set data.process.raster_size > 0")
    if model.get("map_encoder") == "map" and model.get("raster_size", raster) != raster:
        out.append(
            f"model.raster_size={model['raster_size']} but data.process.raster_size={raster}; make them "
            f"agree (conf/model/_mtpp.yaml interpolates it)"
        )
    if model.get("history_features", HISTORY_FEATURES) != HISTORY_FEATURES:
        out.append(
            f"model.history_features={model['history_features']} but the data gives {HISTORY_FEATURES} "
            f"features per step (rel x, y, vx, vy, ax, ay)"
        )
    if model.get("map_encoder") == "lane" and model.get("num_paths", NUM_LANES) != NUM_LANES:
        out.append(
            f"model.num_paths={model['num_paths']} but model=lane predicts one path per candidate lane ({NUM_LANES})"
        )
    return out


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

    def __init__(self, cfg: NetConfig | None = None, **kwargs) -> None:
        """`MTPPNet(NetConfig(...))`, or keyword arguments naming NetConfig fields (`MTPPNet(map_encoder="map")`)."""
        super().__init__()
        c = replace(cfg or NetConfig(), **kwargs)
        residual = CVResidual(
            c.prior,
            c.prior_gate,
            c.prior_power,
            c.offset_scale,
            c.offset_bands,
            c.future_steps,
            c.offset_ridge,
            c.lane_prior,
        )
        self.cfg = c
        self.map_kind, self.decoding, self.incremental = c.map_encoder, c.decoding, c.incremental
        self.future_steps, self.num_paths = c.future_steps, c.num_paths
        self.motion_encoder = MotionEncoder(
            c.history_features, c.d_model, c.encoder_layers, c.heads, c.ff_dim, c.dropout
        )
        self.map_encoder = build_map_encoder(c.map_encoder, c.raster_size, c.lane_points, c.num_paths, c.map_dim)
        self.fusion = nn.Linear(self.motion_encoder.out_dim + self.map_encoder.out_dim, c.fusion_dim)
        self.classifier = MLP(c.fusion_dim, c.classifier_dim, c.num_paths)
        self.memory_proj = nn.Linear(c.fusion_dim, c.d_model)
        if c.map_encoder == "lane":
            self.cond_proj: nn.Module = nn.Linear(c.map_dim, c.d_model)  # lane k's encoding -> token
        else:
            self.cond_proj = nn.Embedding(c.num_paths, c.d_model)  # learned mode tokens
        self.decoder = MotionDecoder(
            c.d_model,
            c.decoder_layers,
            c.heads,
            c.ff_dim,
            c.dropout,
            c.generator_dim,
            max(64, c.future_steps + 1),
            c.position_scale,
        )
        residual.init_output(self.decoder.generator.fc2)  # prior=cv: the decoder starts as exactly CV
        self.residual = residual  # decoder outputs -> positions (prior=cv: offsets from constant velocity)
        self._register_load_state_dict_pre_hook(upgrade_state_dict, with_module=True)  # older checkpoints' factors

    def forward(
        self, features: Tensor, lanes: Tensor, lane_mask: Tensor, raster: Tensor, future: Tensor | None = None
    ) -> ModelOutput:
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
        memory = self.memory(fused, per_lane)  # (B*K, 2, D)
        if self.decoding == "nar" and future is not None:  # teacher forcing, in the decoder's own output space
            target = self.residual.to_decoder_space(future, features)  # (B, T, 2)
            paths = self.decoder.teacher_forced(memory, target.unsqueeze(1).expand(-1, k, -1, -1).flatten(0, 1))
        elif self.incremental:
            paths = self.decoder.rollout_cached(memory, self.future_steps)  # (B*K, T, 2)
        else:
            paths = self.decoder.rollout_naive(memory, self.future_steps)  # (B*K, T, 2)
        paths = self.residual.to_positions(paths.view(b, k, -1, 2), features, lanes, lane_mask)  # (B, K, T, 2) m
        return ModelOutput(paths, logits, logits.softmax(dim=-1))

    def memory(self, fused: Tensor, per_lane: Tensor | None) -> Tensor:
        """(B*K, 2, D) the decoder's memory tokens of each path, [fusion(b), cond(b, k)], from the fused features
        (B, fusion_dim) and the lanes' encodings (B, K, map_dim) (None: the learned mode tokens)."""
        b, k = fused.shape[0], self.num_paths
        if per_lane is not None:
            cond = self.cond_proj(per_lane)  # (B, K, D)
        else:
            cond = self.cond_proj.weight.unsqueeze(0).expand(b, -1, -1)  # (B, K, D)
        mem = self.memory_proj(fused).unsqueeze(1).expand(-1, k, -1)  # (B, K, D)
        return torch.stack([mem, cond], dim=2).flatten(0, 1)  # (B*K, 2, D)
