"""The CV-residual head of MTPPNet (model.prior=cv): the decoder's outputs are offsets from the constant-velocity
path, gated for slow agents, grown with the horizon and scaled per step and speed band; and the closed-form
least-squares fit of those factors (callbacks.offset_scale_fit). prior=none (the paper) is the identity."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence

import torch
from torch import nn

from mtpp.domain import NUSC_DT
from mtpp.errors import SettingError
from mtpp.rules import one_of, positive

log = logging.getLogger(__name__)

PRIOR = one_of("none", "cv")  # model.prior
PRIOR_POWER = positive()  # model.prior_power
# model keys of the head that belong to a fine-tuning, at their pre-training values: the offsets' per-step factors
# (and their speed bands) start at 1 when it begins (a pre-training has none); models.module.FINETUNE_ONLY adds freeze
FINETUNE_ONLY = {"offset_scale": False, "offset_bands": []}
FACTOR = "residual.offset_scale.factor"  # the factors' name in the network's state dict
LEGACY_FACTOR = "offset_scale.factor"  # their name in checkpoints from before this head
# network tensors a starting checkpoint (init_from) may lack: they start as the identity (a pre-training has none)
STARTS_AT_IDENTITY = ("residual.offset_scale.",)


class OffsetScale(nn.Module):
    """prior=cv: one learned factor per future step on the decoded offsets from the CV path, 1 at the start
    (the network as it was), per band of the agents' speed (`edges`, m/s; none: one band). Fitted by a
    fine-tuning that leaves the decoder as it is (model.freeze), it is a per-horizon (and per-speed)
    least-squares shrinkage of the offsets toward CV: 0 is CV itself, 1 the decoder's offsets in full. It is
    absent from a pre-training (mtpp.stages), whose checkpoint the fine-tuning starts from."""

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


class CVResidual(nn.Module):
    """Between the decoder's space and positions. prior=cv: step t's position is the CV path's plus the decoded
    offset times ((t + 1) / T)^power (the ramp: short horizons, where CV is hard to beat, stay close to it; power
    2 is the way a constant acceleration departs from CV, a t^2 / 2), times the gate (a standing car stands) and,
    with offset_scale, the factors of the agent's speed band (`bands`: speed edges, m/s). prior=none: identity.

    Args: prior (none | cv), gate (m per step, 0: off), power, offset_scale, bands, steps (T): NetConfig's
    prior, prior_gate, prior_power, offset_scale, offset_bands, future_steps."""

    def __init__(
        self, prior: str, gate: float, power: float, offset_scale: bool, bands: tuple[float, ...], steps: int
    ) -> None:
        super().__init__()
        PRIOR.check("model.prior", prior, SettingError)
        PRIOR_POWER.check("model.prior_power", power, SettingError)
        if offset_scale and prior != "cv":
            raise ValueError("offset_scale scales the offsets from the CV path: it needs prior='cv'")
        if bands and not offset_scale:
            raise ValueError("offset_bands are speed bands of the offsets' factors: they need offset_scale=true")
        if list(bands) != sorted(set(bands)) or any(e <= 0 for e in bands):
            raise ValueError(f"offset_bands must be increasing speeds > 0 (m/s), got {list(bands)}")
        self.prior, self.gate_step, self.steps = prior, gate, steps
        self.register_buffer("ramp", (torch.arange(1, steps + 1) / steps) ** power, persistent=False)  # (T,)
        self.offset_scale = OffsetScale(steps, tuple(bands)) if offset_scale else None

    def init_output(self, layer: nn.Linear) -> None:
        """prior=cv: the decoder's output layer starts at zero, so a new network is exactly CV."""
        if self.prior == "cv":
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def to_positions(self, decoded: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """(B, K, T, 2) m, frame positions of the decoder's outputs `decoded` (B, K, T, 2) for inputs `features`
        (B, H, F); on the outputs only, the factors (the decoder's own space stays the ramp's)."""
        if self.prior == "none":
            return decoded
        ramp = self.ramp.to(decoded.dtype)[None].expand(decoded.shape[0], -1)  # (B, T)
        if self.offset_scale is not None:
            ramp = ramp * self.offset_scale(self.speed(features)).to(decoded.dtype)
        prior = self.cv_path(features)  # (B, T, 2)
        return prior.unsqueeze(1) + decoded * (ramp * self.gate(features)[:, None])[:, None, :, None]

    def to_decoder_space(self, future: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """(B, T, 2): the true future (B, T, 2) in the decoder's own output space (NAR teacher forcing): positions,
        or the offsets from CV over ramp and gate (a gate floored at 1e-3, so a standing car's stays finite)."""
        if self.prior == "none":
            return future
        scale = self.ramp.to(future.dtype)[:, None] * self.gate(features).clamp(min=1e-3)[:, None, None]
        return (future - self.cv_path(features)) / scale

    @staticmethod
    def last_step(features: torch.Tensor) -> torch.Tensor:
        """(B, 2) m: the input history's last displacement (features[..., :2] are positions), what CV repeats."""
        return features[:, -1, :2] - features[:, -2, :2]

    @classmethod
    def speed(cls, features: torch.Tensor) -> torch.Tensor:
        """(B,) m/s: the last input step's length over the keyframe period (the speed CV extrapolates)."""
        return cls.last_step(features).norm(dim=-1) / NUSC_DT

    def cv_path(self, features: torch.Tensor) -> torch.Tensor:
        """(B, T, 2) the constant-velocity path in the frame (the last displacement of the input history repeated:
        exactly the CV baseline on the same inputs)."""
        step = self.last_step(features)  # (B, 2) m per future step
        n = torch.arange(1, self.steps + 1, device=features.device, dtype=features.dtype)  # (T,)
        return step.unsqueeze(1) * n[None, :, None]  # (B, T, 2)

    def gate(self, features: torch.Tensor) -> torch.Tensor:
        """(B,) in [0, 1]: the share of the decoded offsets a sample keeps: its last input step's length over
        the gate (m per step), capped at 1; all ones when the gate is off. A standing car is predicted to
        stand (as CV does); from gate / 0.5 s on (1 m/s at 0.5 m), the offsets count fully."""
        if self.gate_step <= 0:
            return features.new_ones(features.shape[0])
        return (self.last_step(features).norm(dim=-1) / self.gate_step).clamp(max=1.0)

    def band(self, features: torch.Tensor) -> torch.Tensor:
        """(B,) long, offset_scale: each agent's speed band (the row of its factors)."""
        return self.offset_scale.band(self.speed(features))

    def param_groups(self, params: Iterable[nn.Parameter], lr: float) -> list[dict]:
        """The optimiser's groups of the model's `params`: the trained ones but the factors, then the factors at
        their own rate `lr` (model.offset_scale_lr) while they train; empty groups left out."""
        own = {id(p) for p in self.parameters()}
        groups = [{"params": [p for p in params if p.requires_grad and id(p) not in own]}]
        if self.offset_scale is not None and self.offset_scale.factor.requires_grad:
            groups.append({"params": [self.offset_scale.factor], "lr": lr})
        return [g for g in groups if g["params"]]


def loaded_name(key: str) -> str:
    """The name a checkpoint tensor loads as: the factors of checkpoints from before this head (`offset_scale.
    factor` below the network) load as `residual.offset_scale.factor`."""
    above = key[: -len(LEGACY_FACTOR)]  # "" or "<parent>." for the factors of older checkpoints
    if key.endswith(LEGACY_FACTOR) and (above == "" or above.endswith(".")) and not above.endswith("residual."):
        return above + FACTOR
    return key


def loaded_shape(key: str, shape: tuple[int, ...]) -> tuple[int, ...]:
    """The shape a checkpoint tensor (`key` as loaded) takes when loaded: factors of checkpoints from before the
    speed bands, (T,), load as one band, (1, T)."""
    return (1, *shape) if key.endswith(FACTOR) and len(shape) == 1 else shape


def upgrade_state_dict(module: nn.Module, state_dict: dict, prefix: str, *_) -> None:
    """A load_state_dict pre-hook of the network: older checkpoints' factors under their names and shapes of
    today (`loaded_name`, `loaded_shape`), in place."""
    for key in [k for k in state_dict if k.startswith(prefix)]:
        name = loaded_name(key)
        shape = loaded_shape(name, tuple(state_dict[key].shape))
        if name != key or shape != tuple(state_dict[key].shape):
            state_dict[name] = state_dict.pop(key).reshape(shape)


def saved_factors(ckpt: dict) -> tuple[list[float], torch.Tensor] | None:
    """(speed edges in m/s, (bands, T) factors) of the offsets in a loaded MTPPModule checkpoint; None without."""
    state = {loaded_name(k): v for k, v in ckpt["state_dict"].items()}
    factor = state.get("net." + FACTOR)
    if factor is None:
        return None
    edges = list(ckpt.get("hyper_parameters", {}).get("offset_bands") or ())
    return edges, factor.reshape(loaded_shape(FACTOR, tuple(factor.shape)))


@torch.no_grad()
def fit_offset_scale(
    pl_module, loader, scenes: torch.Tensor | None = None, shrink: Sequence[float] | None = None
) -> torch.Tensor:
    """(bands, T) the factors of `pl_module`'s offsets (its labelled paths) fitted on `loader`'s samples
    (`least_squares_factors`); `scenes` (cache rows -> scene) is needed for `shrink`."""
    head = pl_module.net.residual
    was_training = pl_module.training
    pl_module.eval()
    saved = head.offset_scale.factor.detach().clone()
    head.offset_scale.factor.fill_(1.0)
    offsets, residuals, bands, rows = [], [], [], []
    try:
        for batch in loader:
            batch = batch.to(pl_module.device)
            out = pl_module(batch)
            label = pl_module.classification_target(out, batch)  # (B,)
            chosen = out.paths[torch.arange(len(batch), device=label.device), label]  # (B, T, 2)
            prior = head.cv_path(batch.features)  # (B, T, 2)
            offsets.append((chosen - prior).double().cpu())
            residuals.append((batch.future - prior).double().cpu())
            bands.append(head.band(batch.features).cpu())
            rows.append(batch.index.cpu())
    finally:
        head.offset_scale.factor.copy_(saved)
        pl_module.train(was_training)
    scene = None if scenes is None or shrink is None else scenes[torch.cat(rows)]
    return least_squares_factors(
        torch.cat(offsets), torch.cat(residuals), torch.cat(bands), len(saved), scene, shrink
    ).float()


def _ls(o: torch.Tensor, r: torch.Tensor, fallback: torch.Tensor) -> torch.Tensor:
    """(T,) per-step least-squares factor of offsets o on residuals r, both (N, T, 2), clamped at 0; `fallback`
    (T,) where the offsets are all zero (no samples)."""
    num, den = (o * r).sum(dim=(0, 2)), (o * o).sum(dim=(0, 2))
    return torch.where(den > 0, num / den.clamp(min=1e-12), fallback).clamp(min=0.0)


def _nested_multiplier(
    o: torch.Tensor, r: torch.Tensor, scene: torch.Tensor, grid: torch.Tensor
) -> torch.Tensor | None:
    """(T,) the multiplier of `grid` (G,) per step whose factors, refitted without each scene s of `scene` (N,),
    best predict s's samples (summed displacement over the left-out scenes' samples); None with fewer than two
    scenes (nothing to choose on)."""
    names = torch.unique(scene)
    if len(names) < 2:
        return None
    err = torch.zeros(len(grid), o.shape[1], dtype=o.dtype)  # (G, T)
    for name in names:
        held = scene == name
        f = _ls(o[~held], r[~held], torch.ones(o.shape[1], dtype=o.dtype))  # (T,) without the held-out scene
        pred = grid[:, None, None, None] * (f[:, None] * o[held])[None]  # (G, n, T, 2)
        err += (pred - r[held][None]).norm(dim=-1).sum(dim=1)
    return grid[err.argmin(dim=0)]  # the first (smallest) multiplier on a tie


def least_squares_factors(
    offsets: torch.Tensor,
    residuals: torch.Tensor,
    band: torch.Tensor,
    bands: int,
    scene: torch.Tensor | None = None,
    shrink: Sequence[float] | None = None,
) -> torch.Tensor:
    """(bands, T): per speed band and step, the least-squares factor f of `offsets` (N, T, 2) on `residuals`
    (N, T, 2) (truth - CV), over the samples of that band (`band` (N,) long); a band without offsets takes the
    factor fitted on all samples (and 1 where there are none at all). With `shrink` and `scene` (N,), each
    factor is multiplied by the multiplier m of `shrink` minimising, over the band's training scenes s, the
    summed displacement |m f_(-s) o - r| of scene s's samples at that step, with f_(-s) fitted without s. A band
    with fewer than two scenes takes the multipliers chosen so on all samples pooled (its own factors unchecked
    would be a one-scene fit); with fewer than two scenes in all, the factors stay as fitted (logged)."""
    ones = torch.ones(offsets.shape[1], dtype=offsets.dtype)
    pooled = _ls(offsets, residuals, ones)
    grid = None if shrink is None or scene is None else torch.tensor(sorted(shrink), dtype=offsets.dtype)
    pooled_choice = None if grid is None else _nested_multiplier(offsets, residuals, scene, grid)
    if grid is not None and pooled_choice is None:
        log.warning("offset_scale: fewer than two training scenes, so no nested choice: the factors are not shrunk")
    out = torch.empty(bands, offsets.shape[1], dtype=offsets.dtype)
    for k in range(bands):
        o, r = offsets[band == k], residuals[band == k]
        out[k] = _ls(o, r, pooled)
        if grid is None or pooled_choice is None:
            continue
        own = _nested_multiplier(o, r, scene[band == k], grid)
        out[k] = out[k] * (own if own is not None else pooled_choice)
    return out
