"""The MTPP network as a plain nn.Module: motion encoder + map encoder -> fusion -> lane classifier and
motion decoder (3 paths). The LightningModule wraps it; export and benchmarks use it directly."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import nn

from mtpp.domain import NUSC_DT
from mtpp.models.decoders import MotionDecoder
from mtpp.models.encoders import MotionEncoder
from mtpp.models.layers import MLP
from mtpp.models.map_encoders import build_map_encoder

DECODINGS = ("ar", "nar")
PRIORS = ("none", "cv")


@dataclass(frozen=True)
class NetConfig:
    """Every size and switch of MTPPNet (conf/model/_mtpp.yaml sets the same keys, with units)."""

    map_encoder: str = "lane"  # none | map | lane: which map input conditions the paths
    decoding: str = "ar"  # ar | nar: own outputs fed back in training, or teacher forcing
    d_model: int = 128  # Transformer width
    encoder_layers: int = 6  # motion encoder layers (paper: 6)
    decoder_layers: int = 6  # motion decoder layers (paper: 6)
    heads: int = 8  # attention heads per layer (paper: 8)
    ff_dim: int = 512  # feed-forward hidden size per layer (paper: 512)
    dropout: float = 0.1  # dropout probability in the Transformer layers
    fusion_dim: int = 512  # fusion linear layer output size (paper: 512)
    map_dim: int = 32  # map/lane encoder FC output size (paper: 32), per lane in lane mode
    history_features: int = 6  # per-step history features (mtpp.data.batch.HISTORY_FEATURES)
    future_steps: int = 12  # predicted steps: 6 s at 2 Hz (= data.process.future_steps)
    num_paths: int = 3  # predicted paths: one per candidate lane, or learned modes
    lane_points: int = 18  # centreline points per lane (= data.process.points_ahead + 1)
    raster_size: int = 64  # raster side in cells (= data.process.raster_size; map_encoder=map only)
    classifier_dim: int = 256  # lane classifier hidden size (paper: MLP {256, 3})
    generator_dim: int = 256  # trajectory generator hidden size (paper: MLP {256, 2})
    position_scale: float = 10.0  # m; decoder positions are divided by it on input, outputs multiplied
    incremental: bool = True  # key/value-cached rollout (False: the naive re-run, reference)
    prior: str = "none"  # none (paper: the decoder outputs positions) | cv: offsets from constant velocity, x (t+1)/T
    prior_gate: float = (
        0.0  # m per step; prior=cv: offsets x min(1, last step / prior_gate), a standing car stays (0: off)
    )
    prior_power: float = 1.0  # prior=cv: the offsets grow as ((t+1)/T)^power (2: as a constant acceleration's)
    offset_scale: bool = (
        False  # prior=cv: a learned factor per future step on the offsets (starts at 1, see OffsetScale)
    )
    offset_bands: tuple[float, ...] = ()  # m/s; offset_scale: speed edges of bands with factors of their own


NET_KEYS = tuple(f.name for f in fields(NetConfig))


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
        if c.decoding not in DECODINGS:
            raise ValueError(f"decoding must be one of {DECODINGS}, got {c.decoding!r}")
        if c.prior not in PRIORS:
            raise ValueError(f"prior must be one of {PRIORS}, got {c.prior!r}")
        if not c.prior_power > 0:
            raise ValueError(f"prior_power must be > 0, got {c.prior_power!r}")
        if c.offset_scale and c.prior != "cv":
            raise ValueError("offset_scale scales the offsets from the CV path: it needs prior='cv'")
        if c.offset_bands and not c.offset_scale:
            raise ValueError("offset_bands are speed bands of the offsets' factors: they need offset_scale=true")
        if list(c.offset_bands) != sorted(set(c.offset_bands)) or any(e <= 0 for e in c.offset_bands):
            raise ValueError(f"offset_bands must be increasing speeds > 0 (m/s), got {list(c.offset_bands)}")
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
        # prior=cv: step t's offset from the CV path is the decoder's output times ((t + 1) / T)^prior_power, so
        # that short horizons, where CV is hard to beat, stay close to it (power 2: the way a constant
        # acceleration departs from CV, a t^2 / 2); the output layer starts at zero (= exactly CV)
        ramp = (torch.arange(1, c.future_steps + 1) / c.future_steps) ** c.prior_power
        self.register_buffer("offset_ramp", ramp, persistent=False)
        if c.prior == "cv":
            nn.init.zeros_(self.decoder.generator.fc2.weight)
            nn.init.zeros_(self.decoder.generator.fc2.bias)
        self.offset_scale = OffsetScale(c.future_steps, c.offset_bands) if c.offset_scale else None

    def forward(
        self,
        features: torch.Tensor,
        lanes: torch.Tensor,
        lane_mask: torch.Tensor,
        raster: torch.Tensor,
        future: torch.Tensor | None = None,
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
        probs = logits.softmax(dim=-1)  # (B, K)

        if per_lane is not None:
            cond = self.cond_proj(per_lane)  # (B, K, D)
        else:
            cond = self.cond_proj.weight.unsqueeze(0).expand(b, -1, -1)  # (B, K, D)
        mem = self.memory_proj(fused).unsqueeze(1).expand(-1, k, -1)  # (B, K, D)
        memory = torch.stack([mem, cond], dim=2).flatten(0, 1)  # (B*K, 2, D)

        prior = self.prior_path(features)  # (B, T, 2) or None
        if self.decoding == "nar" and future is not None:
            # the decoder works in its own output space: positions, or the ramp-scaled offsets from CV
            scale = (
                None
                if prior is None
                else (
                    self.offset_ramp.to(future.dtype)[:, None]
                    * self.offset_gate(features).clamp(min=1e-3)[:, None, None]
                )
            )
            target = future if prior is None else (future - prior) / scale
            fut = target.unsqueeze(1).expand(-1, k, -1, -1).flatten(0, 1)  # (B*K, T, 2)
            paths = self.decoder.teacher_forced(memory, fut)  # (B*K, T, 2)
        elif self.incremental:
            paths = self.decoder.rollout_cached(memory, self.future_steps)  # (B*K, T, 2)
        else:
            paths = self.decoder.rollout_naive(memory, self.future_steps)  # (B*K, T, 2)
        paths = paths.view(b, k, -1, 2)
        if prior is not None:  # (B, K, T, 2): offsets from constant velocity, grown with the horizon -> positions
            ramp = self.offset_ramp.to(paths.dtype)[None].expand(b, -1)  # (B, T)
            if self.offset_scale is not None:  # on the outputs only: the decoder's own space stays the ramp's
                ramp = ramp * self.offset_scale(self.speed(features)).to(paths.dtype)
            paths = prior.unsqueeze(1) + paths * (ramp * self.offset_gate(features)[:, None])[:, None, :, None]
        return ModelOutput(paths, logits, probs)

    def offset_gate(self, features: torch.Tensor) -> torch.Tensor:
        """(B,) in [0, 1]: the share of the decoded offsets a sample keeps: its last input step's length over
        `prior_gate` (m per step), capped at 1; all ones when the gate is off. A standing car is predicted to
        stand (as CV does); from prior_gate / 0.5 s on (1 m/s at 0.5 m), the offsets count fully."""
        if self.cfg.prior_gate <= 0:
            return features.new_ones(features.shape[0])
        return (self.last_step(features).norm(dim=-1) / self.cfg.prior_gate).clamp(max=1.0)

    @staticmethod
    def last_step(features: torch.Tensor) -> torch.Tensor:
        """(B, 2) m: the input history's last displacement (features[..., :2] are positions), what CV repeats."""
        return features[:, -1, :2] - features[:, -2, :2]

    def speed(self, features: torch.Tensor) -> torch.Tensor:
        """(B,) m/s: the last input step's length over the keyframe period (the speed CV extrapolates)."""
        return self.last_step(features).norm(dim=-1) / NUSC_DT

    def prior_path(self, features: torch.Tensor) -> torch.Tensor | None:
        """prior=cv: (B, T, 2) the constant-velocity path in the frame (the last displacement of the input
        history, features[..., :2], repeated: exactly the CV baseline on the same inputs); prior=none: None."""
        if self.cfg.prior == "none":
            return None
        step = self.last_step(features)  # (B, 2) m per future step
        n = torch.arange(1, self.future_steps + 1, device=features.device, dtype=features.dtype)  # (T,)
        return step.unsqueeze(1) * n[None, :, None]  # (B, T, 2)


class OffsetScale(nn.Module):
    """prior=cv: one learned factor per future step on the decoded offsets from the CV path, 1 at the start
    (the network as it was), per band of the agents' speed (`edges`, m/s; none: one band). Fitted by a
    fine-tuning that leaves the decoder as it is (model.freeze), it is a per-horizon (and per-speed)
    least-squares shrinkage of the offsets toward CV: 0 is CV itself, 1 the decoder's offsets in full. It is
    absent from a pre-training (mtpp.pretrain), whose checkpoint the fine-tuning starts from."""

    def __init__(self, steps: int, edges: tuple[float, ...] = ()) -> None:
        super().__init__()
        self.factor = nn.Parameter(torch.ones(len(edges) + 1, steps))  # (bands, T)
        self.register_buffer("edges", torch.tensor(edges, dtype=torch.float32), persistent=False)  # (bands - 1,)

    def band(self, speed: torch.Tensor) -> torch.Tensor:
        """(B,) long: the band of each speed (m/s); an edge belongs to the band above it."""
        return torch.bucketize(speed, self.edges.to(speed.dtype), right=True)

    def forward(self, speed: torch.Tensor) -> torch.Tensor:
        """(B, T): each agent's factors, from its speed (B,) in m/s."""
        return self.factor[self.band(speed)]

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        key = prefix + "factor"
        if key in state_dict and state_dict[key].dim() == 1:  # (T,): a checkpoint from before the speed bands
            state_dict[key] = state_dict[key][None]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
