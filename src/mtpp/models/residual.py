"""The CV-residual head of MTPPNet (model.prior=cv): the decoder's outputs are offsets from the constant-velocity
path, gated for slow agents, grown with the horizon and scaled per step and speed band (model.offset_scale) or
corrected by a linear map per step and speed band in the agent's heading frame (model.offset_ridge); with
model.lane_prior, a speed band's factors may shrink toward LANE_CV (constant velocity along the car's own lane,
mtpp.baselines.lane_following) instead of CV; and the closed-form fits of these on real training scenes
(callbacks.offset_scale_fit). prior=none (the paper) is the identity."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence

import torch
from torch import nn

from mtpp.baselines.lane_following import lane_following
from mtpp.domain import NUSC_DT
from mtpp.errors import SettingError
from mtpp.rules import one_of, positive

log = logging.getLogger(__name__)

PRIOR = one_of("none", "cv")  # model.prior
PRIOR_POWER = positive()  # model.prior_power
# model keys of the head that belong to a fine-tuning, at their pre-training values: the offsets' per-step factors
# (and their speed bands) start at 1 when it begins (a pre-training has none); models.module.FINETUNE_ONLY adds freeze
FINETUNE_ONLY = {"offset_scale": False, "offset_ridge": False, "offset_bands": [], "lane_prior": False}
FACTOR = "residual.offset_scale.factor"  # the factors' name in the network's state dict
LEGACY_FACTOR = "offset_scale.factor"  # their name in checkpoints from before this head
# network tensors a starting checkpoint (init_from) may lack: they start as the identity (a pre-training has none)
STARTS_AT_IDENTITY = ("residual.offset_scale.", "residual.offset_ridge.", "residual.lane_weight")
LANE_WEIGHT = "residual.lane_weight"  # the per-band choice of LANE_CV (1) or CV (0) as the factors' shrink target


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


def heading(step: torch.Tensor) -> torch.Tensor:
    """(B, 2) unit vectors along the last input displacements `step` (B, 2); +x for a standing agent."""
    norm = step.norm(dim=-1, keepdim=True)
    return torch.where(norm > 1e-6, step / norm.clamp(min=1e-6), torch.tensor([1.0, 0.0], dtype=step.dtype))


def to_heading(v: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """(..., 2) along- and cross-track parts of frame vectors v (B, ..., 2) for headings u (B, 2)."""
    u = u.reshape(u.shape[0], *([1] * (v.dim() - 2)), 2)
    return torch.stack([(v * u).sum(-1), u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]], dim=-1)


def from_heading(h: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """(..., 2) frame vectors of along/cross parts h (B, ..., 2) for headings u (B, 2) (to_heading's inverse)."""
    u = u.reshape(u.shape[0], *([1] * (h.dim() - 2)), 2)
    ux, uy = u[..., 0], u[..., 1]
    return torch.stack([h[..., 0] * ux - h[..., 1] * uy, h[..., 0] * uy + h[..., 1] * ux], dim=-1)


class OffsetRidge(nn.Module):
    """prior=cv, model.offset_ridge: the decoded offsets from CV, corrected by a linear map per speed band (`edges`,
    m/s) and future step, in the agent's heading frame (along and across its last input displacement): the
    corrected offset at step t is W_t [o_along, o_cross, level_t], with level_t = gate x ramp_t (a constant
    offset that grows with the horizon and that a standing car lacks). W starts as [I | 0], the network as it
    was; W = 0 is CV itself. Unlike offset_scale's factors it can correct the offsets (a bias along the track,
    a mix of along and across), not only shrink them. Fitted in closed form by ridge regression on the real
    training scenes (`ridge_weights`, callbacks.offset_scale_fit), never by the optimiser."""

    FEATURES = 3  # o_along, o_cross, level

    def __init__(self, steps: int, edges: tuple[float, ...] = ()) -> None:
        super().__init__()
        weight = torch.zeros(len(edges) + 1, steps, 2, self.FEATURES)  # (bands, T, 2, J)
        weight[..., 0, 0] = weight[..., 1, 1] = 1.0
        self.weight = nn.Parameter(weight)
        self.register_buffer("edges", torch.tensor(edges, dtype=torch.float32), persistent=False)

    def band(self, speed: torch.Tensor) -> torch.Tensor:
        """(B,) long: the band of each speed (m/s); an edge belongs to the band above it."""
        return torch.bucketize(speed, self.edges.to(speed.dtype), right=True)

    @staticmethod
    def regressors(offsets: torch.Tensor, u: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        """(B, K, T, J): the regressors of frame offsets (B, K, T, 2), headings u (B, 2), levels (B, T)."""
        along_cross = to_heading(offsets, u)  # (B, K, T, 2)
        lvl = level[:, None, :, None].expand(-1, offsets.shape[1], -1, 1).to(offsets.dtype)
        return torch.cat([along_cross, lvl], dim=-1)

    def forward(self, offsets: torch.Tensor, u: torch.Tensor, level: torch.Tensor, speed: torch.Tensor):
        """(B, K, T, 2) corrected frame offsets of `offsets` (B, K, T, 2), for headings u (B, 2), levels (B, T)
        and speeds (B,) m/s."""
        w = self.weight[self.band(speed)].to(offsets.dtype)  # (B, T, 2, J)
        corrected = torch.einsum("btcj,bktj->bktc", w, self.regressors(offsets, u, level))
        return from_heading(corrected, u)


class CVResidual(nn.Module):
    """Between the decoder's space and positions. prior=cv: step t's position is the CV path's plus the decoded
    offset times ((t + 1) / T)^power (the ramp: short horizons, where CV is hard to beat, stay close to it; power
    2 is the way a constant acceleration departs from CV, a t^2 / 2), times the gate (a standing car stands) and,
    with offset_scale, the factors of the agent's speed band (`bands`: speed edges, m/s). prior=none: identity.

    With lane_prior, a band whose `lane_weight` is 1 shrinks toward LANE_CV instead: position = P + f (network - P)
    with P = CV + w (LANE_CV - CV), w the band's weight (0 or 1, chosen with the factors by the fit), so f = 0 gives
    LANE_CV and f = 1 the network's own path; it needs the sample's lanes (`to_positions`).

    Args: prior (none | cv), gate (m per step, 0: off), power, offset_scale, bands, steps (T), ridge, lane_prior:
    NetConfig's prior, prior_gate, prior_power, offset_scale, offset_bands, future_steps, offset_ridge, lane_prior."""

    def __init__(
        self,
        prior: str,
        gate: float,
        power: float,
        offset_scale: bool,
        bands: tuple[float, ...],
        steps: int,
        ridge: bool = False,
        lane_prior: bool = False,
    ) -> None:
        super().__init__()
        PRIOR.check("model.prior", prior, SettingError)
        PRIOR_POWER.check("model.prior_power", power, SettingError)
        if offset_scale and prior != "cv":
            raise ValueError("offset_scale scales the offsets from the CV path: it needs prior='cv'")
        if ridge and (prior != "cv" or offset_scale):
            raise ValueError(
                "offset_ridge corrects the offsets from the CV path: it needs prior='cv', offset_scale=false"
            )
        if lane_prior and not offset_scale:
            raise ValueError("lane_prior chooses the target the offsets' factors shrink to: it needs offset_scale=true")
        if bands and not (offset_scale or ridge):
            raise ValueError("offset_bands are speed bands of the offsets' factors: they need offset_scale=true")
        if list(bands) != sorted(set(bands)) or any(e <= 0 for e in bands):
            raise ValueError(f"offset_bands must be increasing speeds > 0 (m/s), got {list(bands)}")
        self.prior, self.gate_step, self.steps = prior, gate, steps
        self.register_buffer("ramp", (torch.arange(1, steps + 1) / steps) ** power, persistent=False)  # (T,)
        self.offset_scale = OffsetScale(steps, tuple(bands)) if offset_scale else None
        self.offset_ridge = OffsetRidge(steps, tuple(bands)) if ridge else None
        self.lane_weight: torch.Tensor | None
        if lane_prior:  # (bands,) 0: CV, 1: LANE_CV; the fit sets it (callbacks.offset_scale_fit), saved with the model
            self.register_buffer("lane_weight", torch.zeros(len(bands) + 1))
        else:
            self.lane_weight = None

    def init_output(self, layer: nn.Linear) -> None:
        """prior=cv: the decoder's output layer starts at zero, so a new network is exactly CV."""
        if self.prior == "cv":
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def to_positions(
        self,
        decoded: torch.Tensor,
        features: torch.Tensor,
        lanes: torch.Tensor | None = None,
        lane_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, K, T, 2) m, frame positions of the decoder's outputs `decoded` (B, K, T, 2) for inputs `features`
        (B, H, F); on the outputs only, the factors (the decoder's own space stays the ramp's), and with lane_prior
        the lanes (B, 3, P, 2) and lane_mask (B, 3) of the samples (without them: CV's target)."""
        if self.prior == "none":
            return decoded
        ramp = self.ramp.to(decoded.dtype)[None].expand(decoded.shape[0], -1)  # (B, T)
        prior = self.cv_path(features)  # (B, T, 2)
        if self.offset_scale is not None:
            factor = self.offset_scale(self.speed(features)).to(decoded.dtype)  # (B, T)
            ramp = ramp * factor
            if self.lane_weight is not None and lanes is not None and bool(self.lane_weight.any()):
                w = self.lane_weight[self.band(features)].to(decoded.dtype)  # (B,)
                prior = prior + (w[:, None] * (1 - factor))[..., None] * self.lane_offset(features, lanes, lane_mask)
        level = ramp * self.gate(features)[:, None]  # (B, T)
        offsets = decoded * level[:, None, :, None]  # (B, K, T, 2)
        if self.offset_ridge is not None:
            u = heading(self.last_step(features))
            offsets = self.offset_ridge(offsets, u, level, self.speed(features))
        return prior.unsqueeze(1) + offsets

    def to_decoder_space(self, future: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """(B, T, 2): the true future (B, T, 2) in the decoder's own output space (NAR teacher forcing): positions,
        or the offsets from CV over ramp and gate (a gate floored at 1e-3, so a standing car's stays finite)."""
        if self.prior == "none":
            return future
        scale = self.ramp.to(future.dtype)[:, None] * self.gate(features).clamp(min=1e-3)[:, None, None]
        return (future - self.cv_path(features)) / scale

    def lane_offset(self, features: torch.Tensor, lanes: torch.Tensor, lane_mask: torch.Tensor) -> torch.Tensor:
        """(B, T, 2) m: LANE_CV's path minus CV's for the inputs (B, H, F) and lanes (B, 3, P, 2), lane_mask (B, 3);
        no gradient (mtpp.baselines.lane_following, on the CPU)."""
        history = features[..., :2].detach().double().cpu().numpy()
        lane = lane_following(history, lanes.detach().double().cpu().numpy(), lane_mask.detach().cpu().numpy())
        path = torch.from_numpy(lane - history[:, -1:, :]).to(features.device, features.dtype)  # from the origin
        return path - self.cv_path(features).detach()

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
        """(B,) long, offset_scale or offset_ridge: each agent's speed band (the row of its factors or weights)."""
        head = self.offset_scale if self.offset_scale is not None else self.offset_ridge
        return head.band(self.speed(features))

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
def labelled_offsets(pl_module, loader, param: nn.Parameter, identity: torch.Tensor) -> dict[str, torch.Tensor]:
    """Over `loader`'s samples, with the head's `param` set to `identity` (the network's own offsets; restored after,
    and the module's train mode too): {"offsets": (N, T, 2) of the labelled path from CV, "residuals": (N, T, 2)
    truth - CV, "band": (N,), "rows": (N,) cache rows, "heading": (N, 2), "level": (N, T) gate x ramp, and with
    lane_prior "lane": (N, T, 2) LANE_CV - CV}, float64 on the CPU. What the closed-form fits of the factors, the
    lane prior and the ridge read."""
    head = pl_module.net.residual
    was_training = pl_module.training
    pl_module.eval()
    saved = param.detach().clone()
    param.copy_(identity.expand_as(saved))
    names = ("offsets", "residuals", "band", "rows", "heading", "level")
    names += ("lane",) if head.lane_weight is not None else ()
    keep: dict[str, list] = {k: [] for k in names}
    try:
        for batch in loader:
            batch = batch.to(pl_module.device)
            out = pl_module(batch)
            label = pl_module.classification_target(out, batch)  # (B,)
            chosen = out.paths[torch.arange(len(batch), device=label.device), label]  # (B, T, 2)
            prior = head.cv_path(batch.features)  # (B, T, 2)
            keep["offsets"].append((chosen - prior).double().cpu())
            keep["residuals"].append((batch.future - prior).double().cpu())
            keep["band"].append(head.band(batch.features).cpu())
            keep["rows"].append(batch.index.cpu())
            keep["heading"].append(heading(head.last_step(batch.features)).double().cpu())
            keep["level"].append((head.ramp.to(prior.dtype)[None] * head.gate(batch.features)[:, None]).double().cpu())
            if "lane" in keep:
                keep["lane"].append(head.lane_offset(batch.features, batch.lanes, batch.lane_mask).double().cpu())
    finally:
        param.copy_(saved)
        pl_module.train(was_training)
    return {k: torch.cat(v) for k, v in keep.items()}


def fit_offset_scale(
    pl_module, loader, scenes: torch.Tensor | None = None, shrink: Sequence[float] | None = None
) -> torch.Tensor:
    """(bands, T) the factors of `pl_module`'s offsets (its labelled paths) fitted on `loader`'s samples
    (`least_squares_factors`); `scenes` (cache rows -> scene) is needed for `shrink`."""
    factor = pl_module.net.residual.offset_scale.factor
    d = labelled_offsets(pl_module, loader, factor, torch.ones(()))
    scene = None if scenes is None or shrink is None else scenes[d["rows"]]
    return least_squares_factors(d["offsets"], d["residuals"], d["band"], len(factor), scene, shrink).float()


def fit_lane_prior(
    pl_module, loader, scenes: torch.Tensor | None, shrink: Sequence[float] | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """((bands, T) factors, (bands,) lane weights) of `pl_module`'s offsets fitted on `loader`'s samples, each
    band shrinking toward CV or LANE_CV as `lane_or_cv_factors` chooses."""
    head = pl_module.net.residual
    factor = head.offset_scale.factor
    d = labelled_offsets(pl_module, loader, factor, torch.ones(()))
    scene = None if scenes is None or shrink is None else scenes[d["rows"]]
    f, w = lane_or_cv_factors(d["offsets"], d["residuals"], d["lane"], d["band"], len(factor), scene, shrink)
    return f.float(), w.float()


def lane_or_cv_factors(
    offsets: torch.Tensor,
    residuals: torch.Tensor,
    lane: torch.Tensor,
    band: torch.Tensor,
    bands: int,
    scene: torch.Tensor | None,
    shrink: Sequence[float] | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """((bands, T) factors, (bands,) weights 0 | 1): per speed band, the factors shrinking toward CV
    (`least_squares_factors` of the offsets from CV) or toward LANE_CV (the same of the offsets and residuals from
    LANE_CV: minus `lane` (N, T, 2), LANE_CV - CV), whichever the nested leave-one-training-scene-out scores better
    (the held-out scenes' summed displacement at the multipliers it chose, over the band's steps). A band where it
    cannot choose (no `shrink`, or fewer than two training scenes) keeps CV."""
    f_cv, e_cv = least_squares_factors(offsets, residuals, band, bands, scene, shrink, held_out=True)
    f_lane, e_lane = least_squares_factors(offsets - lane, residuals - lane, band, bands, scene, shrink, held_out=True)
    use = e_lane < e_cv  # (bands,) never where both are inf (no choice)
    return torch.where(use[:, None], f_lane, f_cv), use.to(offsets.dtype)


def _ls(o: torch.Tensor, r: torch.Tensor, fallback: torch.Tensor) -> torch.Tensor:
    """(T,) per-step least-squares factor of offsets o on residuals r, both (N, T, 2), clamped at 0; `fallback`
    (T,) where the offsets are all zero (no samples)."""
    num, den = (o * r).sum(dim=(0, 2)), (o * o).sum(dim=(0, 2))
    return torch.where(den > 0, num / den.clamp(min=1e-12), fallback).clamp(min=0.0)


def _nested_multiplier(
    o: torch.Tensor, r: torch.Tensor, scene: torch.Tensor, grid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """((T,) the multiplier of `grid` (G,) per step whose factors, refitted without each scene s of `scene` (N,),
    best predict s's samples, (T,) that summed displacement over the left-out scenes' samples); None with fewer
    than two scenes (nothing to choose on)."""
    names = torch.unique(scene)
    if len(names) < 2:
        return None
    err = torch.zeros(len(grid), o.shape[1], dtype=o.dtype)  # (G, T)
    for name in names:
        held = scene == name
        f = _ls(o[~held], r[~held], torch.ones(o.shape[1], dtype=o.dtype))  # (T,) without the held-out scene
        pred = grid[:, None, None, None] * (f[:, None] * o[held])[None]  # (G, n, T, 2)
        err += (pred - r[held][None]).norm(dim=-1).sum(dim=1)
    best = err.argmin(dim=0)  # the first (smallest) multiplier on a tie
    return grid[best], err.gather(0, best[None])[0]


def least_squares_factors(
    offsets: torch.Tensor,
    residuals: torch.Tensor,
    band: torch.Tensor,
    bands: int,
    scene: torch.Tensor | None = None,
    shrink: Sequence[float] | None = None,
    held_out: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """(bands, T): per speed band and step, the least-squares factor f of `offsets` (N, T, 2) on `residuals`
    (N, T, 2) (truth - CV), over the samples of that band (`band` (N,) long); a band without offsets takes the
    factor fitted on all samples (and 1 where there are none at all). With `shrink` and `scene` (N,), each
    factor is multiplied by the multiplier m of `shrink` minimising, over the band's training scenes s, the
    summed displacement |m f_(-s) o - r| of scene s's samples at that step, with f_(-s) fitted without s. A band
    with fewer than two scenes takes the multipliers chosen so on all samples pooled (its own factors unchecked
    would be a one-scene fit); with fewer than two scenes in all, the factors stay as fitted (logged). held_out:
    also (bands,) each band's summed held-out displacement over its steps at its own chosen multipliers (inf where
    it had no choice of its own)."""
    ones = torch.ones(offsets.shape[1], dtype=offsets.dtype)
    pooled_factors = _ls(offsets, residuals, ones)
    grid = None if shrink is None or scene is None else torch.tensor(sorted(shrink), dtype=offsets.dtype)
    pooled = None if grid is None else _nested_multiplier(offsets, residuals, scene, grid)
    pooled_choice = None if pooled is None else pooled[0]
    if grid is not None and pooled_choice is None:
        log.warning("offset_scale: fewer than two training scenes, so no nested choice: the factors are not shrunk")
    out = torch.empty(bands, offsets.shape[1], dtype=offsets.dtype)
    err = torch.full((bands,), float("inf"), dtype=offsets.dtype)
    for k in range(bands):
        o, r = offsets[band == k], residuals[band == k]
        out[k] = _ls(o, r, pooled_factors)
        if grid is None or pooled_choice is None:
            continue
        own = _nested_multiplier(o, r, scene[band == k], grid)
        out[k] = out[k] * (own[0] if own is not None else pooled_choice)
        if own is not None:
            err[k] = own[1].sum()
    return (out, err) if held_out else out


def fit_offset_ridge(pl_module, loader, scenes: torch.Tensor | None, lambdas: Sequence[float]) -> torch.Tensor:
    """(bands, T, 2, J) the weights of `pl_module`'s offset_ridge fitted on `loader`'s samples (`ridge_weights`,
    on the labelled paths' offsets of the network as it is, W = [I | 0]); `scenes` (cache rows -> scene) drives
    the nested choice of the ridge strength."""
    weight = pl_module.net.residual.offset_ridge.weight
    d = labelled_offsets(pl_module, loader, weight, OffsetRidge(weight.shape[1]).weight.detach())
    u = d["heading"]
    x = OffsetRidge.regressors(d["offsets"][:, None], u, d["level"])[:, 0]  # (N, T, J)
    scene = None if scenes is None else scenes[d["rows"]]
    return ridge_weights(x, to_heading(d["residuals"], u), d["band"], len(weight), scene, lambdas).float()


def _ridge(x: torch.Tensor, r: torch.Tensor, lam: float) -> torch.Tensor:
    """(T, 2, J): per step, the ridge regression of residuals r (N, T, 2) on regressors x (N, T, J), strength lam
    (toward W = 0, which is CV)."""
    j = x.shape[-1]
    a = torch.einsum("ntj,ntk->tjk", x, x) + lam * torch.eye(j, dtype=x.dtype)  # (T, J, J)
    b = torch.einsum("ntj,ntc->tjc", x, r)  # (T, J, 2)
    return torch.linalg.solve(a, b).transpose(1, 2)  # (T, 2, J)


def _nested_lambda(x: torch.Tensor, r: torch.Tensor, scene: torch.Tensor, grid: Sequence[float]) -> float | None:
    """The strength of `grid` whose fits without each scene s of `scene` (N,) best predict s's samples (their
    displacement summed over every step); the largest on a tie; None with fewer than two scenes."""
    names = torch.unique(scene)
    if len(names) < 2:
        return None
    lams = sorted(grid, reverse=True)  # argmin takes the first: the strongest shrinkage on a tie
    err = torch.zeros(len(lams), dtype=x.dtype)
    for name in names:
        held = scene == name
        for i, lam in enumerate(lams):
            w = _ridge(x[~held], r[~held], lam)
            err[i] += (torch.einsum("tcj,ntj->ntc", w, x[held]) - r[held]).norm(dim=-1).sum()
    return float(lams[int(err.argmin())])


def ridge_weights(
    x: torch.Tensor,
    residuals: torch.Tensor,
    band: torch.Tensor,
    bands: int,
    scene: torch.Tensor | None,
    lambdas: Sequence[float],
) -> torch.Tensor:
    """(bands, T, 2, J): per speed band, the ridge regression (per step and heading-frame coordinate) of the
    `residuals` (N, T, 2) = truth - CV on the regressors `x` (N, T, J) of `OffsetRidge`, its strength chosen from
    `lambdas` by a nested leave-one-training-scene-out over the band's scenes (`scene` (N,)). A band with fewer than
    two scenes takes the strength chosen on all samples pooled, and a band without samples the pooled fit; with
    fewer than two scenes in all, the strongest of `lambdas` (the closest to CV; logged)."""
    if not lambdas or any(lam <= 0 for lam in lambdas):
        raise ValueError(f"ridge strengths must be > 0, at least one; got {list(lambdas)}")
    pooled = None if scene is None else _nested_lambda(x, residuals, scene, lambdas)
    if pooled is None:
        log.warning("offset_ridge: fewer than two training scenes, so no nested choice: the strongest ridge is used")
        pooled = max(lambdas)
    out = torch.empty(bands, x.shape[1], 2, x.shape[2], dtype=x.dtype)
    for k in range(bands):
        mine = band == k
        if not mine.any():
            out[k] = _ridge(x, residuals, pooled)
            continue
        own = None if scene is None else _nested_lambda(x[mine], residuals[mine], scene[mine], lambdas)
        lam = own if own is not None else pooled
        out[k] = _ridge(x[mine], residuals[mine], lam)
        log.info("offset_ridge: band %d, %d samples, ridge strength %g", k, int(mine.sum()), lam)
    return out
