"""model.lane_prior: a speed band's offsets' factors shrink toward LANE_CV instead of CV where the fit chooses it
(models.residual). Known answers: weight 1 and factor 0 give the LANE_CV baseline exactly, factor 1 the network's
own path, weight 0 the CV head as before; the fit picks LANE_CV for scenes driven along their lanes and CV for scenes
driven straight, by the nested leave-one-training-scene-out."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_model_options import _constant_output
from test_models import TINY, batch

from mtpp.baselines.lane_following import lane_following
from mtpp.models import MTPPNet
from mtpp.models.residual import lane_or_cv_factors


def bent_batch(b: int = 4):
    """A batch whose histories drive along +x at 5-7 m/s and whose middle lanes bend left (a quarter circle)."""
    out = batch(b)
    r = 30.0
    a = np.linspace(0, np.pi / 2, 18)
    arc = torch.tensor(np.stack([r * np.sin(a), r - r * np.cos(a)], 1), dtype=torch.float32)
    for i in range(b):
        step = 2.5 + 0.5 * i  # m per 0.5 s
        out.history[i] = torch.stack([torch.arange(-4, 1) * step, torch.zeros(5)], -1)
        out.lanes[i, 1] = arc
        out.lane_mask[i, 1] = True
    out.features[..., :2] = out.history
    return out


def net(**kw) -> MTPPNet:
    torch.manual_seed(0)
    m = MTPPNet(map_encoder="lane", prior="cv", offset_scale=True, lane_prior=True, offset_bands=(8.0,), **TINY, **kw)
    _constant_output(m)
    return m.eval()


def test_weight_and_factor_give_lane_cv_cv_or_the_network():
    b = bent_batch()
    args = (b.features, b.lanes, b.lane_mask, b.raster)
    lane = net()
    head = lane.residual
    lane_cv = lane_following(b.history.double().numpy(), b.lanes.double().numpy(), b.lane_mask.numpy())
    lane_cv = torch.from_numpy(lane_cv)
    with torch.no_grad():
        own = lane(*args).paths  # weight 0 at the start: CV's head, the network's offsets in full
        head.lane_weight.fill_(1.0)
        torch.testing.assert_close(lane(*args).paths, own)  # factor 1: the network's own path, whatever the target
        head.offset_scale.factor.zero_()
        shrunk = lane(*args).paths  # factor 0, weight 1: LANE_CV on every path
        torch.testing.assert_close(shrunk, lane_cv[:, None].float().expand_as(shrunk), atol=1e-4, rtol=0)
        head.lane_weight.zero_()
        cv = head.cv_path(b.features)
        torch.testing.assert_close(lane(*args).paths, cv[:, None].expand_as(shrunk))  # weight 0: CV
    assert "residual.lane_weight" in lane.state_dict()
    with pytest.raises(ValueError, match="lane_prior .* needs offset_scale=true"):
        MTPPNet(prior="cv", lane_prior=True)


def test_the_fit_chooses_lane_cv_where_the_scenes_follow_their_lanes():
    """Offsets o (the network's, from CV) of no use and lane offsets D (LANE_CV - CV). Band 0: truths on LANE_CV
    (residuals = D) in three scenes: weight 1, factors 0. Band 1: truths on CV (residuals 0): weight 0, factors
    0. Without shrink (no nested choice) both bands keep CV."""
    g = torch.Generator().manual_seed(0)
    n = 12
    o = torch.randn(n, 12, 2, generator=g, dtype=torch.float64)
    lane = torch.randn(n, 12, 2, generator=g, dtype=torch.float64) * torch.linspace(0, 3, 12)[None, :, None]
    band = torch.tensor([0] * 6 + [1] * 6)
    scene = torch.tensor([0, 1, 2] * 2 + [3, 4, 5] * 2)
    r = torch.where((band == 0)[:, None, None], lane, torch.zeros_like(lane))
    grid = [0.0, 0.25, 0.5, 0.75, 1.0]
    f, w = lane_or_cv_factors(o, r, lane, band, 2, scene, grid)
    assert w.tolist() == [1.0, 0.0]
    assert torch.equal(f, torch.zeros(2, 12, dtype=torch.float64))
    _, w_plain = lane_or_cv_factors(o, r, lane, band, 2, scene, None)
    assert w_plain.tolist() == [0.0, 0.0]
    _, w_one = lane_or_cv_factors(o, r, lane, band, 2, torch.zeros_like(scene), grid)  # one scene: no choice
    assert w_one.tolist() == [0.0, 0.0]


def test_the_factor_table_names_each_bands_target():
    from mtpp.report.speed import factor_table

    factor = np.array([[0.1] * 12, [0.0] * 12])
    table = factor_table({"scene-A": ([8.0], factor)}, targets={"scene-A": ["LANE_CV", "CV"]})
    assert "| scene-A | 0-8 | LANE_CV | 0.10 |" in table and "| scene-A | >= 8 | CV | 0.00 |" in table
    assert "target" not in factor_table({"scene-A": ([8.0], factor)})
