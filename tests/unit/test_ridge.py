"""The ridge correction of the CV-residual head (model.offset_ridge) on hand-built answers: the heading frame, the
identity start, the closed-form fit recovering a known map, the nested choice refusing a map that does not carry
over between scenes, and the fit through the Lightning callback on a tiny run's datamodule."""

from __future__ import annotations

import math

import pytest
import torch
from test_residual import head, straight

from mtpp.models.residual import OffsetRidge, from_heading, heading, ridge_weights, to_heading


def test_heading_frame_is_along_and_left_of_the_last_step():
    u = heading(torch.tensor([[0.0, 3.0], [0.0, 0.0]]))  # moving +y; standing (then +x)
    assert torch.equal(u, torch.tensor([[0.0, 1.0], [1.0, 0.0]]))
    v = torch.tensor([[[0.0, 2.0], [1.0, 0.0]], [[0.0, 2.0], [1.0, 0.0]]])  # (B, 2 points, 2)
    h = to_heading(v, u)
    assert torch.equal(h[0], torch.tensor([[2.0, 0.0], [0.0, -1.0]]))  # ahead 2 m; 1 m to the right (cross < 0)
    assert torch.equal(h[1], v[1])  # +x heading: the frame itself
    torch.manual_seed(0)
    u = heading(torch.randn(4, 2))
    v = torch.randn(4, 3, 5, 2)
    torch.testing.assert_close(from_heading(to_heading(v, u), u), v)


def test_ridge_starts_as_the_network_and_zero_is_cv():
    f = straight(1.0)
    h = head(ridge=True, bands=(8.0,))
    decoded = torch.randn(2, 3, 12, 2)
    torch.testing.assert_close(h.to_positions(decoded, f), head().to_positions(decoded, f))  # W = [I | 0]
    with torch.no_grad():
        h.offset_ridge.weight.zero_()
    torch.testing.assert_close(h.to_positions(decoded, f), h.cv_path(f)[:, None].expand(-1, 3, -1, -1))
    with torch.no_grad():  # a pure bias along the track: 1 m behind CV per unit level, whatever was decoded
        h.offset_ridge.weight[..., 0, 2] = -1.0
    offset = h.to_positions(decoded, f) - h.cv_path(f)[:, None]  # moving +x at 2 m/s: along = +x
    ramp = torch.arange(1, 13.0) / 12
    torch.testing.assert_close(offset[..., 0], -ramp.expand(2, 3, -1))
    torch.testing.assert_close(offset[..., 1], torch.zeros(2, 3, 12))
    with pytest.raises(ValueError, match="offset_ridge .* needs prior='cv', offset_scale=false"):
        head(ridge=True, offset_scale=True)


def _samples(n: int, w: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 12, 3, generator=g, dtype=torch.float64)
    x[..., 2] = 1.0
    r = torch.einsum("tcj,ntj->ntc", w, x) + 0.01 * torch.randn(n, 12, 2, generator=g, dtype=torch.float64)
    return x, r


def test_ridge_weights_recover_a_map_that_holds_in_every_scene():
    w = torch.zeros(12, 2, 3, dtype=torch.float64)
    w[:, 0, 0], w[:, 0, 2], w[:, 1, 1] = 0.5, -0.8, 1.0  # along halved, 0.8 m behind, across kept
    parts = [_samples(200, w, s) for s in range(3)]
    x, r = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
    scene = torch.arange(3).repeat_interleave(200)
    got = ridge_weights(x, r, torch.zeros(600, dtype=torch.long), 1, scene, [0.1, 1e5])
    torch.testing.assert_close(got[0], w, atol=5e-3, rtol=0)  # the nested choice keeps the weak ridge
    strong = ridge_weights(x, r, torch.zeros(600, dtype=torch.long), 1, None, [0.1, 1e5])  # no scenes: strongest
    assert strong.abs().max() < 0.05 * w.abs().max() * 10


def test_nested_choice_drops_a_map_that_flips_between_scenes():
    """Band 0's map is the same in every scene (kept); band 1's flips sign from scene to scene, so a fit without a
    scene predicts it worse than CV: the strongest ridge (W near 0, CV) is chosen for it."""
    w = torch.zeros(12, 2, 3, dtype=torch.float64)
    w[:, 0, 0] = w[:, 1, 1] = 1.0
    xs, rs, bands, scenes = [], [], [], []
    for s in range(3):
        for band, sign in ((0, 1.0), (1, (-1.0) ** s)):
            x, r = _samples(100, sign * w, 10 * s + band)
            xs, rs = xs + [x], rs + [r]
            bands.append(torch.full((100,), band))
            scenes.append(torch.full((100,), s))
    got = ridge_weights(torch.cat(xs), torch.cat(rs), torch.cat(bands), 2, torch.cat(scenes), [0.1, 1e6])
    torch.testing.assert_close(got[0], w, atol=1e-2, rtol=0)
    assert got[1].abs().max() < 0.05
    with pytest.raises(ValueError, match="ridge strengths must be > 0"):
        ridge_weights(torch.cat(xs), torch.cat(rs), torch.cat(bands), 2, None, [])


def test_offset_ridge_regressors_carry_the_level():
    offsets = torch.zeros(2, 1, 12, 2)
    u = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    level = torch.linspace(0, 1, 12).expand(2, -1)
    x = OffsetRidge.regressors(offsets, u, level)
    assert x.shape == (2, 1, 12, 3) and torch.equal(x[..., 2], level[:, None])
    assert math.isclose(float(x[..., :2].abs().sum()), 0.0)


def test_the_callback_fits_the_ridge_on_the_runs_training_split(tiny_datamodule, tmp_path):
    """FitOffsetScale with model.offset_ridge: the weights leave the identity, are the fit of ridge_weights on the
    training split, and stay fixed (no gradient) while the classifier trains; lambdas are required."""
    import lightning as L
    from test_models import TINY

    from mtpp.callbacks import FitOffsetScale
    from mtpp.errors import ConfigError
    from mtpp.models import MTPPModule
    from mtpp.models.residual import fit_offset_ridge

    frozen = ["motion_encoder", "map_encoder", "fusion", "memory_proj", "cond_proj", "decoder"]  # as experiment=real
    module = MTPPModule(map_encoder="lane", prior="cv", offset_ridge=True, offset_bands=(8.0,), freeze=frozen, **TINY)
    start = module.net.residual.offset_ridge.weight.detach().clone()
    trainer = L.Trainer(
        max_epochs=1,
        limit_train_batches=2,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        default_root_dir=tmp_path,
        callbacks=[FitOffsetScale(lambdas=[1.0, 100.0])],
    )
    dm = tiny_datamodule(tmp_path / "cache")
    trainer.fit(module, datamodule=dm)
    ridge = module.net.residual.offset_ridge
    assert not ridge.weight.requires_grad and not torch.equal(ridge.weight, start)
    scenes = torch.tensor(dm.cache.arrays["scene"], dtype=torch.long)
    again = fit_offset_ridge(module, dm.eval_dataloader("train"), scenes, [1.0, 100.0])  # the paths' net is frozen
    torch.testing.assert_close(ridge.weight, again)
    with pytest.raises(ConfigError, match="lambdas"):
        FitOffsetScale(lambdas=[0.0])
    with pytest.raises(ConfigError, match="model.offset_ridge needs ridge strengths"):
        FitOffsetScale().on_fit_start(L.Trainer(max_epochs=1, logger=False, default_root_dir=tmp_path), module)
