"""The CV-residual head (mtpp.models.residual) with hand-built known answers: the CV path, the gate, the ramp, the
decoder's space and back, its parameter groups, and checkpoints from before the head (their factors' old name)."""

from __future__ import annotations

import lightning as L
import pytest
import torch
from test_models import TINY

from mtpp.models import CVResidual, MTPPModule, MTPPNet
from mtpp.models.residual import saved_factors


def straight(step: float = 1.0, b: int = 2, h: int = 5) -> torch.Tensor:
    """(B, H, 6) features whose positions (features[..., :2]) move `step` m per step along +x, ending at 0."""
    features = torch.zeros(b, h, 6)
    features[..., 0] = torch.arange(-(h - 1), 1.0) * step
    return features


def head(**kw) -> CVResidual:
    args = dict(prior="cv", gate=0.0, power=1.0, offset_scale=False, bands=(), steps=12)
    return CVResidual(**{**args, **kw})


def test_cv_path_of_a_straight_history_is_one_metre_a_step():
    f = straight(1.0)
    h = head()
    want = torch.stack([torch.arange(1, 13.0), torch.zeros(12)], -1)  # 1 ... 12 m along x
    assert torch.equal(h.cv_path(f), want.expand(2, -1, -1))
    assert torch.equal(h.last_step(f), torch.tensor([[1.0, 0.0]] * 2))
    assert torch.equal(h.speed(f), torch.full((2,), 2.0))  # 1 m per 0.5 s
    zero = torch.zeros(2, 3, 12, 2)
    assert torch.equal(h.to_positions(zero, f), want.expand(2, 3, -1, -1))  # no offsets: CV itself


def test_offsets_grow_with_the_ramp_and_the_gate_halves_them_at_half_its_speed():
    f = straight(1.0)
    decoded = torch.ones(2, 1, 12, 2)
    cv = head().cv_path(f)[:, None]
    ramp = (torch.arange(1, 13.0) / 12)[:, None]  # (T, 1)
    torch.testing.assert_close(head().to_positions(decoded, f) - cv, ramp.expand(2, 1, -1, 2))
    torch.testing.assert_close(head(power=2.0).to_positions(decoded, f) - cv, (ramp**2).expand(2, 1, -1, 2))
    assert torch.equal(head(gate=2.0).gate(f), torch.full((2,), 0.5))  # 1 m per step, gate 2 m per step
    torch.testing.assert_close(head(gate=2.0).to_positions(decoded, f) - cv, 0.5 * ramp.expand(2, 1, -1, 2))
    assert torch.equal(head(gate=0.5).gate(f), torch.ones(2))  # faster than the gate: the offsets in full
    assert torch.equal(head(gate=2.0).gate(straight(0.0)), torch.zeros(2))  # a standing car: CV (it stands)


@pytest.mark.parametrize("gate,power", [(0.0, 1.0), (2.0, 1.0), (0.5, 2.0)])
def test_decoder_space_and_positions_are_inverse(gate, power):
    torch.manual_seed(0)
    f = straight(1.0)
    f[1, :, :2] = torch.cumsum(torch.randn(5, 2), 0)  # any history
    h = head(gate=gate, power=power)
    x = torch.randn(2, 12, 2)
    torch.testing.assert_close(h.to_decoder_space(h.to_positions(x[:, None], f)[:, 0], f), x)
    future = torch.randn(2, 12, 2)
    torch.testing.assert_close(h.to_positions(h.to_decoder_space(future, f)[:, None], f)[:, 0], future)


def test_prior_none_is_the_identity():
    f, x, future = straight(1.0), torch.randn(2, 3, 12, 2), torch.randn(2, 12, 2)
    h = head(prior="none")
    assert h.to_positions(x, f) is x and h.to_decoder_space(future, f) is future


def test_factors_scale_the_offsets_per_speed_band_and_have_their_own_group():
    f = torch.cat([straight(1.0, b=1), straight(5.0, b=1)])  # 2 and 10 m/s
    h = head(offset_scale=True, bands=(8.0,))
    assert h.band(f).tolist() == [0, 1]
    with torch.no_grad():
        h.offset_scale.factor.copy_(torch.stack([torch.zeros(12), torch.full((12,), 2.0)]))
    decoded = torch.ones(2, 1, 12, 2)
    offset = h.to_positions(decoded, f) - h.cv_path(f)[:, None]
    ramp = (torch.arange(1, 13.0) / 12)[:, None].expand(-1, 2)
    assert torch.equal(offset[0, 0], torch.zeros(12, 2))  # factor 0: CV
    torch.testing.assert_close(offset[1, 0], 2.0 * ramp)
    other = torch.nn.Parameter(torch.zeros(3))
    groups = h.param_groups([other, *h.parameters()], lr=0.05)
    assert [len(g["params"]) for g in groups] == [1, 1] and groups[1]["lr"] == 0.05
    module = MTPPModule(map_encoder="lane", prior="cv", offset_scale=True, freeze=["offset_scale"], **TINY)
    assert not module.net.residual.offset_scale.factor.requires_grad  # the head's part, frozen by its name
    assert len(module.configure_optimizers()["optimizer"].param_groups) == 1


def test_state_dicts_from_before_the_head_load(tmp_path):
    """Checkpoints saved before the head hold the factors as net.offset_scale.factor, (T,) or (bands, T): they load
    (load_state_dict, init_from and resume's check_state_fits, load_from_checkpoint) under the head's name."""
    from mtpp.checkpoints import check_state_fits
    from mtpp.fit import init_weights

    torch.manual_seed(0)
    new = MTPPModule(map_encoder="lane", prior="cv", offset_scale=True, offset_bands=[8.0], **TINY)
    factor = torch.rand(2, 12)
    state = {k: v.clone() for k, v in new.state_dict().items() if "offset_scale" not in k}
    old = {**state, "net.offset_scale.factor": factor}  # as saved before the head
    ckpt = {"state_dict": old, "hyper_parameters": dict(new.hparams), "pytorch-lightning_version": L.__version__}
    check_state_fits(ckpt, "old.ckpt", new)
    new.load_state_dict(old)
    assert torch.equal(new.net.residual.offset_scale.factor, factor)
    path = tmp_path / "old.ckpt"
    torch.save(ckpt, path)
    loaded = MTPPModule.load_from_checkpoint(str(path), map_location="cpu")
    assert torch.equal(loaded.net.residual.offset_scale.factor, factor)
    fresh = MTPPModule(map_encoder="lane", prior="cv", offset_scale=True, offset_bands=[8.0], **TINY)
    init_weights(fresh, str(path))
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in fresh.state_dict().items())
    edges, saved = saved_factors(ckpt)
    assert edges == [8.0] and torch.equal(saved, factor)
    one = {**state, "net.offset_scale.factor": factor[0]}  # (T,): from before the speed bands, one band
    net = MTPPNet(map_encoder="lane", prior="cv", offset_scale=True, **TINY)
    net.load_state_dict({k.removeprefix("net."): v for k, v in one.items()})
    assert torch.equal(net.residual.offset_scale.factor, factor[:1])
    assert torch.equal(saved_factors({"state_dict": one})[1], factor[:1])
    assert torch.equal(saved_factors({"state_dict": new.state_dict()})[1], factor)  # the head's own name
    assert saved_factors({"state_dict": state}) is None  # a model without factors
