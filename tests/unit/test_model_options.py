"""Model options beyond the paper (issue "Real traffic"), with known answers: decoding relative to the
constant-velocity prior, the MSE scale and lane-classifier label smoothing in the loss."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from test_models import TINY, batch

from mtpp.baselines.physics import constant_velocity
from mtpp.errors import ConfigError
from mtpp.models import MTPPModule, MTPPNet
from mtpp.models.network import ModelOutput


def _constant_output(net: MTPPNet, value=(0.3, -0.2)) -> None:
    """The decoder's output layer set to the constant `value` (x, y): every decoded offset is `value`."""
    _silence_generator(net)
    with torch.no_grad():
        net.decoder.generator.fc2.bias.copy_(torch.tensor(value))


def _silence_generator(net: MTPPNet) -> None:
    """The decoder's output layer set to zero: every decoded offset (or position) is exactly 0."""
    torch.nn.init.zeros_(net.decoder.generator.fc2.weight)
    torch.nn.init.zeros_(net.decoder.generator.fc2.bias)


@pytest.mark.parametrize("decoding", ["ar", "nar"])
def test_cv_prior_with_zero_offsets_is_the_cv_baseline(decoding):
    torch.manual_seed(0)
    b = batch(5)
    net = MTPPNet(map_encoder="lane", decoding=decoding, prior="cv", **{k: v for k, v in TINY.items()}).eval()
    _silence_generator(net)
    # the prior reads the history as features[..., :2] (rel x, y), as the data pipeline builds them
    b.features[..., :2] = b.history
    cv = torch.as_tensor(constant_velocity(b.history.double().numpy(), steps=12, dt=0.5), dtype=torch.float32)
    for future in (None, b.future):
        out = net(b.features, b.lanes, b.lane_mask, b.raster, future)
        assert out.paths.shape == (5, 3, 12, 2)
        for k in range(3):
            torch.testing.assert_close(out.paths[:, k], cv - b.history[:, -1:], atol=1e-5, rtol=0)


def test_cv_prior_starts_as_cv_and_offsets_grow_with_the_horizon():
    torch.manual_seed(0)
    b = batch(4)
    b.features[..., :2] = b.history
    net = MTPPNet(map_encoder="lane", prior="cv", **TINY).eval()  # a new network is exactly CV
    cv = torch.as_tensor(constant_velocity(b.history.double().numpy(), steps=12, dt=0.5), dtype=torch.float32)
    out = net(b.features, b.lanes, b.lane_mask, b.raster)
    torch.testing.assert_close(out.paths, (cv - b.history[:, -1:])[:, None].expand(-1, 3, -1, -1), atol=1e-5, rtol=0)
    _constant_output(net)  # a constant decoder output c: offset c * (t + 1) / 12 at step t, in metres
    ramp = torch.arange(1, 13) / 12
    offset = out.paths + (10.0 * torch.tensor([0.3, -0.2]) * ramp[:, None])  # position_scale 10 m
    torch.testing.assert_close(net(b.features, b.lanes, b.lane_mask, b.raster).paths, offset, atol=1e-4, rtol=0)


def test_prior_power_shapes_the_offsets_growth():
    torch.manual_seed(0)
    b = batch(4)
    b.features[..., :2] = b.history
    nets = {p: MTPPNet(map_encoder="lane", prior="cv", prior_power=p, **TINY).eval() for p in (1.0, 2.0)}
    nets[2.0].load_state_dict(nets[1.0].state_dict())
    for net in nets.values():
        _constant_output(net)
    cv = torch.as_tensor(constant_velocity(b.history.double().numpy(), steps=12, dt=0.5), dtype=torch.float32)
    cv = (cv - b.history[:, -1:])[:, None]
    t = torch.arange(1, 13) / 12
    for p, net in nets.items():  # a constant output c: offset 10 m * c * ((t + 1) / 12)^p
        want = cv + 10.0 * torch.tensor([0.3, -0.2]) * (t**p)[:, None]
        torch.testing.assert_close(net(b.features, b.lanes, b.lane_mask, b.raster).paths, want.expand(-1, 3, -1, -1))
    # at 1 s (step 2) the quadratic ramp keeps 1/6 of the linear one's offset; both agree at 6 s
    assert float(t[1] ** 2 / t[1]) == pytest.approx(1 / 6) and float(t[-1] ** 2) == 1.0
    with pytest.raises(ValueError, match=r"model.prior_power=0.0: must be a number > 0"):
        MTPPNet(prior="cv", prior_power=0.0)


def test_speed_gate_keeps_standing_cars_standing():
    torch.manual_seed(0)
    b = batch(3)
    b.features[..., :2] = b.history
    b.features[0, -1, :2] = b.features[0, -2, :2]  # sample 0 stands still; sample 1 moves 0.25 m per step
    b.features[1, -1, :2] = b.features[1, -2, :2] + torch.tensor([0.15, 0.2])
    net = MTPPNet(map_encoder="lane", prior="cv", prior_gate=0.5, **TINY).eval()
    _constant_output(net)
    ungated = MTPPNet(map_encoder="lane", prior="cv", **TINY).eval()
    ungated.load_state_dict(net.state_dict())
    gated, free = (n(b.features, b.lanes, b.lane_mask, b.raster).paths for n in (net, ungated))
    assert gated[0].abs().max() == 0.0  # standing, no displacement: CV (zero) exactly
    step = b.features[:, -1, :2] - b.features[:, -2, :2]  # (B, 2) the CV path of the inputs: step x 1..12
    cv = (step[:, None] * torch.arange(1, 13)[None, :, None])[:, None]  # (B, 1, T, 2)
    torch.testing.assert_close(gated[1] - cv[1], 0.5 * (free[1] - cv[1]), atol=1e-5, rtol=0)  # 0.25 / 0.5
    step2 = (b.features[2, -1, :2] - b.features[2, -2, :2]).norm()
    share = min(1.0, float(step2) / 0.5)
    torch.testing.assert_close(gated[2] - cv[2], share * (free[2] - cv[2]), atol=1e-5, rtol=0)


def test_no_prior_with_zero_outputs_stands_still():
    net = MTPPNet(map_encoder="lane", prior="none", **TINY).eval()
    _silence_generator(net)
    b = batch(3)
    out = net(b.features, b.lanes, b.lane_mask, b.raster)
    assert out.paths.abs().max() == 0.0


def test_unknown_prior_is_refused():
    with pytest.raises(ValueError, match="model.prior='lane': must be one of none, cv"):
        MTPPNet(prior="lane")


def _out(paths: torch.Tensor, logits: torch.Tensor) -> ModelOutput:
    return ModelOutput(paths, logits, logits.softmax(-1))


def test_loss_scale_and_label_smoothing_have_known_values():
    b = batch(2)
    b.lane_label = torch.tensor([0, 1])
    paths = b.future[:, None].repeat(1, 3, 1, 1) + 2.0  # every path 2 m off in x and y: MSE = 4 m^2
    logits = torch.tensor([[2.0, 0.0, float("-inf")], [0.0, 1.0, 0.5]])
    ce = F.cross_entropy(logits, b.lane_label)
    plain = MTPPModule(alpha=0.5, **TINY)
    loss, mse, ce_out, _ = plain.loss(_out(paths, logits), b)
    assert mse.item() == pytest.approx(4.0) and ce_out.item() == pytest.approx(ce.item())
    assert loss.item() == pytest.approx(0.5 * 4.0 + 0.5 * ce.item())
    scaled = MTPPModule(alpha=0.5, mse_scale=100.0, **TINY)
    assert scaled.loss(_out(paths, logits), b)[0].item() == pytest.approx(0.5 * 0.04 + 0.5 * ce.item())
    smooth = MTPPModule(alpha=0.0, label_smoothing=0.2, **TINY)
    logp = logits.log_softmax(-1)
    uniform = [-(logp[0, 0] + logp[0, 1]) / 2, -(logp[1].sum()) / 3]  # the padded lane gets no mass
    expected = 0.8 * ce.item() + 0.2 * float(sum(uniform) / 2)
    assert smooth.loss(_out(paths, logits), b)[0].item() == pytest.approx(expected)
    assert math.isfinite(expected)


@pytest.mark.parametrize("bad", [dict(mse_scale=0.0), dict(label_smoothing=1.0), dict(label_smoothing=-0.1)])
def test_bad_loss_options_are_refused(bad):
    with pytest.raises(ConfigError, match=f"model.{next(iter(bad))}"):
        MTPPModule(**bad)


def test_freeze_keeps_the_frozen_parts_and_trains_the_rest():
    torch.manual_seed(0)
    module = MTPPModule(map_encoder="lane", prior="cv", freeze=["motion_encoder", "decoder"], **TINY)
    before = {k: v.clone() for k, v in module.state_dict().items()}
    opt = module.configure_optimizers()["optimizer"]
    trainable = {id(p) for g in opt.param_groups for p in g["params"]}
    assert all(id(p) not in trainable for p in module.net.decoder.parameters())
    assert all(id(p) in trainable for p in module.net.classifier.parameters())
    b = batch(4)
    out = module(b)
    loss = out.paths.square().mean() + F.cross_entropy(out.logits, b.lane_label)
    loss.backward()
    opt.step()
    after = module.state_dict()
    changed = {k.split(".")[1] for k in before if not torch.equal(before[k], after[k])}
    assert "classifier" in changed and not changed & {"motion_encoder", "decoder"}
    with pytest.raises(ConfigError, match="model.freeze: 'head' is not a part of the network"):
        MTPPModule(map_encoder="lane", freeze=["head"], **TINY)


def test_offset_scale_starts_as_the_network_and_shrinks_toward_cv():
    torch.manual_seed(0)
    b = batch(4)
    b.features[..., :2] = b.history
    plain_net = MTPPNet(map_encoder="lane", prior="cv", **TINY).eval()
    _constant_output(plain_net)
    scaled = MTPPNet(map_encoder="lane", prior="cv", offset_scale=True, **TINY).eval()
    missing = scaled.load_state_dict(plain_net.state_dict(), strict=False).missing_keys
    assert missing == ["residual.offset_scale.factor"]  # the one tensor a pre-training without it lacks
    assert scaled.residual.offset_scale.factor.shape == (1, 12)  # one speed band (model.offset_bands=[])
    args = (b.features, b.lanes, b.lane_mask, b.raster)
    torch.testing.assert_close(scaled(*args).paths, plain_net(*args).paths)  # factor 1: the network as it was
    cv = torch.as_tensor(constant_velocity(b.history.double().numpy(), steps=12, dt=0.5), dtype=torch.float32)
    cv = (cv - b.history[:, -1:])[:, None].expand(-1, 3, -1, -1)
    factor = torch.linspace(0.0, 1.0, 12)  # step 0 is CV itself, step 11 the decoded offset in full
    with torch.no_grad():
        scaled.residual.offset_scale.factor.copy_(factor)
    want = cv + (plain_net(*args).paths - cv) * factor[:, None]
    torch.testing.assert_close(scaled(*args).paths, want, atol=1e-5, rtol=0)
    torch.testing.assert_close(scaled(*args).paths[:, :, 0], cv[:, :, 0], atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="offset_scale .* needs prior='cv'"):
        MTPPNet(prior="none", offset_scale=True)


def test_offset_scale_has_its_own_rate_and_fits_the_residual():
    """Everything else frozen, the factors alone are a least-squares fit: with decoded offsets d (a constant
    output) and true residuals 0.5 d, Adam at the factors' rate brings every factor to ~0.5."""
    torch.manual_seed(0)
    parts = ["motion_encoder", "map_encoder", "fusion", "classifier", "memory_proj", "cond_proj", "decoder"]
    module = MTPPModule(
        map_encoder="lane", prior="cv", offset_scale=True, offset_scale_lr=0.05, freeze=parts, **TINY
    ).eval()
    _constant_output(module.net)
    opt = module.configure_optimizers()["optimizer"]
    assert [g["lr"] for g in opt.param_groups] == [0.05]  # only the factors train, at their own rate
    b = batch(8)
    b.features[..., :2] = b.history
    with torch.no_grad():
        cv = module.net.residual.cv_path(b.features)  # (B, T, 2)
        offset = module(b).paths[:, 0] - cv  # factor 1
    target = cv + 0.5 * offset
    for _ in range(200):
        opt.zero_grad()
        out = module(b)
        F.mse_loss(out.paths[:, 0], target).backward()
        opt.step()
    torch.testing.assert_close(
        module.net.residual.offset_scale.factor.detach(), torch.full((1, 12), 0.5), atol=0.02, rtol=0
    )
    both = MTPPModule(map_encoder="lane", prior="cv", offset_scale=True, lr=1e-4, **TINY).configure_optimizers()
    assert [g["lr"] for g in both["optimizer"].param_groups] == [1e-4, 1e-2]


def test_offset_scale_least_squares_fit():
    """Decoded offsets d (a constant output), truths CV + 0.5 d: the fit gives 0.5 at every step, exactly; truths
    CV - 0.5 d would flip the offsets, so the fit stops at 0 (CV itself). The factors in place are kept."""
    from mtpp.models.residual import fit_offset_scale

    torch.manual_seed(0)
    module = MTPPModule(map_encoder="lane", prior="cv", offset_scale=True, **TINY)
    _constant_output(module.net)
    with torch.no_grad():
        module.net.residual.offset_scale.factor.fill_(2.0)  # a fit reads the offsets at factor 1, whatever is in place
    batches = [batch(6), batch(5)]
    for b in batches:
        b.features[..., :2] = b.history
        with torch.no_grad():
            cv = module.net.residual.cv_path(b.features)
            offset = (module(b).paths[torch.arange(len(b)), b.lane_label] - cv) / 2.0
        b.future = cv + 0.5 * offset
    torch.testing.assert_close(fit_offset_scale(module, batches), torch.full((1, 12), 0.5))
    assert torch.equal(module.net.residual.offset_scale.factor, torch.full((1, 12), 2.0)) and module.training
    for b in batches:
        with torch.no_grad():
            cv = module.net.residual.cv_path(b.features)
        b.future = cv - (b.future - cv)
    torch.testing.assert_close(fit_offset_scale(module, batches), torch.zeros(1, 12))


def test_offset_scale_fit_needs_the_runs_datamodule(tmp_path):
    import lightning as L

    from mtpp.callbacks import FitOffsetScale
    from mtpp.errors import MTPPError

    module = MTPPModule(map_encoder="lane", prior="cv", offset_scale=True, **TINY)
    trainer = L.Trainer(max_epochs=1, logger=False, enable_checkpointing=False, default_root_dir=tmp_path)
    with pytest.raises(MTPPError, match="callbacks.offset_scale_fit: fits on the training split"):
        FitOffsetScale().on_fit_start(trainer, module)
    FitOffsetScale().on_fit_start(L.Trainer(max_epochs=0, logger=False, default_root_dir=tmp_path), module)  # 0 epochs
    assert torch.equal(module.net.residual.offset_scale.factor, torch.ones(1, 12))


def test_offset_bands_give_each_speed_its_factors():
    """Bands split at 8 m/s (4 m per 0.5 s step): factors 0 below (CV itself), 1 from 8 m/s on (the network's
    offsets in full); a speed exactly at the edge belongs to the band above."""
    torch.manual_seed(0)
    b = batch(3)
    step = torch.tensor([2.0, 4.0, 6.0])  # m per step: 4, 8 and 12 m/s
    for i, d in enumerate(step):
        b.history[i] = torch.stack([torch.arange(-4, 1) * d, torch.zeros(5)], -1)
    b.features[..., :2] = b.history
    plain_net = MTPPNet(map_encoder="lane", prior="cv", **TINY).eval()
    _constant_output(plain_net)
    banded = MTPPNet(map_encoder="lane", prior="cv", offset_scale=True, offset_bands=(8.0,), **TINY).eval()
    banded.load_state_dict(plain_net.state_dict(), strict=False)
    assert banded.residual.band(b.features).tolist() == [0, 1, 1]
    with torch.no_grad():
        banded.residual.offset_scale.factor.copy_(torch.stack([torch.zeros(12), torch.ones(12)]))
    args = (b.features, b.lanes, b.lane_mask, b.raster)
    got, want = banded(*args).paths, plain_net(*args).paths
    cv = banded.residual.cv_path(b.features)[:, None].expand_as(got)
    torch.testing.assert_close(got[0], cv[0])
    torch.testing.assert_close(got[1:], want[1:])
    assert not torch.allclose(want[0], cv[0])
    with pytest.raises(ValueError, match="offset_bands .* need offset_scale=true"):
        MTPPNet(prior="cv", offset_bands=(8.0,))
    with pytest.raises(ValueError, match="offset_bands must be increasing speeds > 0"):
        MTPPNet(prior="cv", offset_scale=True, offset_bands=(8.0, 4.0))
    # checkpoints from before the bands hold (T,) factors: they load as the one band
    one = MTPPNet(map_encoder="lane", prior="cv", offset_scale=True, **TINY)
    state = {k: v for k, v in one.state_dict().items() if "offset_scale" not in k}
    one.load_state_dict({**state, "offset_scale.factor": torch.full((12,), 0.5)})  # their name, before the head
    assert torch.equal(one.residual.offset_scale.factor, torch.full((1, 12), 0.5))


def test_least_squares_factors_per_band_with_the_nested_choice():
    """Hand-built offsets o and residuals r (truth - CV). Band 0, three scenes, r = 0.5 o everywhere: factor 0.5,
    kept whole (each left-out scene is predicted exactly at multiplier 1). Band 1, two scenes of equal offsets:
    scene A r = o, scene B r = 0; least squares gives 0.5, but fitted without A (f = 0) A's error is |o| whatever
    the multiplier and fitted without B (f = 1) B's error is m |o|: multiplier 0, CV. Band 2 has no samples: the
    factor of all samples pooled; band 3 one scene, r = 0.25 o: factor 0.25. Both take the multipliers chosen on
    all samples pooled (what one band of everything gets). Without shrink: the least-squares factors."""
    from mtpp.callbacks import FitOffsetScale
    from mtpp.models.residual import least_squares_factors

    g = torch.Generator().manual_seed(0)
    o0 = torch.randn(9, 12, 2, generator=g, dtype=torch.float64)
    o1 = torch.randn(4, 12, 2, generator=g, dtype=torch.float64)
    o1 = torch.cat([o1, o1])  # scenes A and B: the same offsets
    o3 = torch.randn(3, 12, 2, generator=g, dtype=torch.float64)
    o = torch.cat([o0, o1, o3])
    r = torch.cat([0.5 * o0, o1[:4], torch.zeros_like(o1[:4]), 0.25 * o3])
    band = torch.tensor([0] * 9 + [1] * 8 + [3] * 3)
    scene = torch.tensor([0, 1, 2] * 3 + [3] * 4 + [4] * 4 + [5] * 3)
    grid = [0.0, 0.25, 0.5, 0.75, 1.0]
    pooled = (o * r).sum(dim=(0, 2)) / (o * o).sum(dim=(0, 2))
    plain = least_squares_factors(o, r, band, 4)
    half, quarter = (torch.full((12,), v, dtype=torch.float64) for v in (0.5, 0.25))
    torch.testing.assert_close(plain, torch.stack([half, half, pooled, quarter]))
    shrunk = least_squares_factors(o, r, band, 4, scene, grid)
    torch.testing.assert_close(shrunk[0], half)
    assert torch.equal(shrunk[1], torch.zeros(12, dtype=torch.float64))
    everything = torch.zeros_like(band)
    chosen = least_squares_factors(o, r, everything, 1, scene, grid)[0] / pooled  # the pooled multipliers
    assert set(chosen.round(decimals=6).tolist()) <= set(grid)
    torch.testing.assert_close(shrunk[2], pooled * chosen)  # no samples: the pooled factor and choice
    torch.testing.assert_close(shrunk[3], quarter * chosen)  # one scene: its factor, the pooled choice
    one_scene = least_squares_factors(o, r, band, 4, torch.zeros_like(scene), grid)  # nothing to choose on
    torch.testing.assert_close(one_scene, plain)
    flipped = least_squares_factors(o, -r, band, 1)  # residuals against the offsets: clamped at 0
    assert torch.equal(flipped, torch.zeros(1, 12, dtype=torch.float64))
    with pytest.raises(ConfigError, match=r"callbacks.offset_scale_fit.shrink=\[2.0\]: multipliers"):
        FitOffsetScale(shrink=[2.0])
    with pytest.raises(ConfigError, match="shrink=0.5: a list of multipliers"):
        FitOffsetScale(shrink=0.5)


def test_checkpoints_from_before_the_speed_bands_still_fit(tmp_path):
    """A checkpoint with (T,) factors fits a one-band model (init_from, resume: check_state_fits) and loads as
    (1, T); a two-band model refuses it in one line."""
    from mtpp.checkpoints import check_state_fits

    old = MTPPModule(map_encoder="lane", prior="cv", offset_scale=True, **TINY)
    state = {k: v.clone() for k, v in old.state_dict().items() if "offset_scale" not in k}
    state["net.offset_scale.factor"] = torch.full((12,), 0.5)  # as saved before the bands (and the head)
    ckpt = {"state_dict": state, "hyper_parameters": {}}
    check_state_fits(ckpt, "old.ckpt", old)
    old.load_state_dict(state)
    assert torch.equal(old.net.residual.offset_scale.factor, torch.full((1, 12), 0.5))
    two = MTPPModule(map_encoder="lane", prior="cv", offset_scale=True, offset_bands=[8.0], **TINY)
    with pytest.raises(ConfigError, match=r"offset_scale.factor: checkpoint \(12,\), config \(2, 12\)"):
        check_state_fits(ckpt, "old.ckpt", two)
