"""MTPP model: the composed configs carry the paper's sizes, forward shapes, lane masking, AR vs NAR,
incremental == naive decoding (the training loop and the fast inference loop), the loss formula, overfitting a
tiny batch, checkpoint round-trip."""

from __future__ import annotations

import itertools
from pathlib import Path

import hydra
import lightning as L
import pytest
import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn
from torch.utils.data import DataLoader

from mtpp.data.batch import Batch
from mtpp.errors import ConfigError, TrainingError
from mtpp.models import LaneEncoder, MTPPModule, MTPPNet, NoMapEncoder, RasterEncoder
from mtpp.models.layers import LayerRollout, cached_layer_step, causal_mask, project_memory

COMBOS = list(itertools.product(["none", "map", "lane"], ["ar", "nar"]))
TINY = dict(
    d_model=16,
    encoder_layers=2,
    decoder_layers=2,
    heads=2,
    ff_dim=32,
    dropout=0.0,
    fusion_dim=32,
    map_dim=8,
    raster_size=16,
    classifier_dim=16,
    generator_dim=16,
)


def sample(h: int = 5, r: int = 16, seed: int | None = None) -> Batch:
    """One random sample (no batch dimension), lanes along +x, the last lane sometimes padded."""
    g = torch.Generator().manual_seed(seed) if seed is not None else None
    future = torch.cumsum(torch.rand(12, 2, generator=g) + torch.tensor([1.0, -0.5]), dim=0)
    lanes = torch.randn(3, 18, 2, generator=g) + torch.arange(18.0)[:, None] * torch.tensor([5.0, 0.0])
    mask = torch.tensor([True, True, bool(torch.rand(1, generator=g) > 0.5)])
    lanes[~mask] = 0.0
    return Batch(
        history=torch.randn(h, 2, generator=g),
        features=torch.randn(h, 6, generator=g),
        future=future,
        lanes=lanes,
        lane_mask=mask,
        lane_label=torch.randint(0, 2, (), generator=g),
        raster=torch.rand(1, r, r, generator=g),
        origin=torch.zeros(2, dtype=torch.float64),
        rotation=torch.zeros((), dtype=torch.float64),
        index=torch.randint(0, 1000, (), generator=g),
    )


def batch(b: int = 4, seed: int = 0) -> Batch:
    return Batch.collate([sample(seed=seed * 1000 + i) for i in range(b)])


def tiny(map_kind: str = "lane", decoding: str = "ar", **kw) -> MTPPModule:
    torch.manual_seed(0)
    return MTPPModule(map_encoder=map_kind, decoding=decoding, **{**TINY, **kw})


@pytest.mark.parametrize("map_kind,decoding", COMBOS)
def test_composed_config_has_paper_sizes(map_kind, decoding, compose_config):
    cfg = compose_config("train", f"model={map_kind}", f"decoding={decoding}")
    module = hydra.utils.instantiate(cfg.model)
    net = module.net
    assert isinstance(module, MTPPModule) and net.decoding == decoding and net.map_kind == map_kind
    enc, dec = net.motion_encoder.encoder.layers, net.decoder.decoder.layers
    assert len(enc) == 6 and len(dec) == 6
    for layer in [*enc, *dec]:
        assert layer.self_attn.num_heads == 8 and layer.linear1.out_features == 512
    assert net.fusion.out_features == 512
    assert (net.classifier.fc1.in_features, net.classifier.fc1.out_features, net.classifier.fc2.out_features) == (
        512,
        256,
        3,
    )
    assert (net.decoder.generator.fc1.out_features, net.decoder.generator.fc2.out_features) == (256, 2)
    if map_kind == "map":
        convs = [m for m in net.map_encoder.cnn if isinstance(m, nn.Conv2d)]
        assert [c.kernel_size[0] for c in convs] == [5, 5, 5, 3] and [c.stride[0] for c in convs] == [2, 2, 1, 1]
        assert isinstance(net.map_encoder, RasterEncoder) and net.map_encoder.fc.out_features == 32
    if map_kind == "lane":
        assert isinstance(net.map_encoder, LaneEncoder)
        conv = net.map_encoder.conv
        assert (conv.in_channels, conv.kernel_size[0], conv.stride[0]) == (2, 3, 2)
        assert net.map_encoder.fc.out_features == 32
    if map_kind == "none":
        assert isinstance(net.map_encoder, NoMapEncoder) and net.map_encoder.out_dim == 0
        x = batch(2)
        flat, per_lane = net.map_encoder(x.raster, x.lanes, x.lane_mask)
        assert flat.shape == (2, 0) and per_lane is None
    assert not any(isinstance(v, DictConfig) for v in module.hparams.values())  # plain values only
    assert module.hparams.process == OmegaConf.to_container(cfg.data.process)  # carried into the checkpoint


@pytest.mark.parametrize("map_kind,decoding", COMBOS)
def test_forward_shapes(map_kind, decoding, compose_config):
    sizes = [f"model.{k}={v}" for k, v in TINY.items() if k != "raster_size"]
    cfg = compose_config(
        "train", f"model={map_kind}", f"decoding={decoding}", *sizes, f"data.process.raster_size={TINY['raster_size']}"
    )
    assert cfg.model.raster_size == TINY["raster_size"]  # interpolated from the data
    module = hydra.utils.instantiate(cfg.model)
    x = batch(3)
    for out in (module(x, future=x.future), module.eval()(x)):
        assert out.paths.shape == (3, 3, 12, 2) and out.logits.shape == out.probs.shape == (3, 3)
        assert torch.allclose(out.probs.sum(-1), torch.ones(3))


def test_padded_lanes_get_probability_zero():
    x = batch(6)
    x.lane_mask[:, 2] = False
    x.lane_mask[0, 0] = False
    out = tiny("lane").eval()(x)
    assert (out.probs[:, 2] == 0).all() and out.probs[0, 0] == 0
    assert torch.isneginf(out.logits[:, 2]).all() and torch.isfinite(out.probs).all()


@pytest.mark.parametrize("map_kind", ["lane", "none"])
def test_metrics_ignore_padded_lanes_paths(map_kind):
    """Lane mode: a padded lane's path (probability 0) is left out of minADE/minFDE even where it is the
    ground truth; a lane-less sample keeps all K, as the network's mask. Learned modes all count."""
    from mtpp.metrics import MinADE, MinFDE

    module = tiny(map_kind).eval()
    x = batch(6)
    x.lane_mask[:, 2] = False
    x.lane_mask[1] = False  # no lane at all (should not happen): every path counts
    with torch.no_grad():
        x.future = module(x).paths[:, 2].clone()  # the padded lane's path is exact (AR eval ignores future)
        _, out = module.model_step(x, "val")
    res = {k: v.item() for k, v in module.val_metrics.compute().items()}
    valid = x.lane_mask | ~x.lane_mask.any(-1, keepdim=True) if map_kind == "lane" else None
    for key, cls in (("val/minADE_3_6s", MinADE), ("val/minFDE_3_6s", MinFDE)):
        ref = cls(12)
        ref.update(out.paths, out.probs, x.future, valid)
        assert res[key] == pytest.approx(ref.compute().item(), rel=1e-5)
    if map_kind == "lane":
        assert res["val/minADE_3_6s"] > 0.1  # only sample 1 may use its third path
    else:
        assert res["val/minADE_3_6s"] < 1e-5


def test_nar_teacher_forcing_uses_ground_truth_ar_does_not():
    x = batch(2)
    other = x.future + 3.0
    nar, ar = tiny("lane", "nar").train(), tiny("lane", "ar").train()  # dropout 0: deterministic
    assert not torch.allclose(nar(x, future=x.future).paths, nar(x, future=other).paths)
    assert torch.equal(ar(x, future=x.future).paths, ar(x, future=other).paths)
    nar.eval()  # inference (no future given) rolls out, as AR does with the same weights
    rolled = nar(x).paths
    assert not torch.allclose(rolled, nar(x, future=x.future).paths)  # not the teacher-forced pass
    nar.net.decoding = "ar"
    assert torch.equal(rolled, nar(x, future=other).paths)


@pytest.mark.parametrize("map_kind", ["none", "map", "lane"])
def test_incremental_matches_naive(map_kind):
    module = tiny(map_kind, dropout=0.1, decoder_layers=3).eval()
    x = batch(5)
    cached = module(x).paths  # gradients on: the autograd loop
    with torch.no_grad():
        fast = module(x).paths  # the inference loop
        module.net.incremental = False
        naive = module(x).paths
    assert (cached - naive).abs().max() < 1e-5 and (fast - naive).abs().max() < 1e-5


def test_cached_layer_step_matches_layer_pre_and_post_norm():
    torch.manual_seed(0)
    for norm_first in (False, True):
        layer = nn.TransformerDecoderLayer(16, 4, 32, 0.1, batch_first=True, norm_first=norm_first).eval()
        tgt, mem = torch.randn(3, 7, 16), torch.randn(3, 2, 16)
        full = layer(tgt, mem, tgt_mask=causal_mask(7, tgt.device))  # (3, 7, 16)
        kv, cache, steps = project_memory(layer.multihead_attn, mem), [], []
        for t in range(7):
            y, cache = cached_layer_step(layer, tgt[:, t : t + 1], cache, kv)
            steps.append(y)
        assert (torch.cat(steps, 1) - full).abs().max() < 1e-5


@pytest.mark.parametrize("norm_first,activation,memory_len", [(False, "relu", 2), (True, "gelu", 3)])
def test_layer_rollout_matches_layer(norm_first, activation, memory_len):
    """The inference step over its preallocated cache gives the layer's causal output position by position
    (MTPP's two memory tokens take the sigmoid form of the cross-attention, other lengths the softmax)."""
    torch.manual_seed(0)
    layer = nn.TransformerDecoderLayer(
        16, 4, 32, 0.1, activation=activation, batch_first=True, norm_first=norm_first
    ).eval()
    tgt, mem = torch.randn(3, 7, 16), torch.randn(3, memory_len, 16)
    with torch.no_grad():
        full = layer(tgt, mem, tgt_mask=causal_mask(7, tgt.device))  # (3, 7, 16)
        rollout = LayerRollout(layer, mem, steps=7)
        steps = torch.stack([rollout.step(tgt[:, t], t) for t in range(7)], dim=1)  # (3, 7, 16)
    assert (steps - full).abs().max() < 1e-5


def test_fast_rollout_equals_naive_at_paper_sizes():
    """Inference (eval, no grad) takes the fast loop; at the paper's sizes its paths equal the naive rollout's
    to 1e-5 m, and it leaves the parameters untouched."""
    torch.manual_seed(0)
    net = MTPPNet(map_encoder="lane").eval()  # paper sizes, dropout 0.1 (off in eval)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    x = Batch.collate([sample(r=64, seed=i) for i in range(4)])  # the paper's 64x64 raster
    args = (x.features, x.lanes, x.lane_mask, x.raster)
    with torch.no_grad():
        fast = net(*args).paths
        net.incremental = False
        naive = net(*args).paths
    assert fast.shape == (4, 3, 12, 2) and (fast - naive).abs().max() < 1e-5
    assert all(torch.equal(v, net.state_dict()[k]) for k, v in before.items())


def test_fast_rollout_only_without_grad_and_dropout():
    """The decoder picks the autograd/dropout loop whenever it trains or gradients are on; both loops agree."""
    module = tiny("lane", "ar", dropout=0.2)
    dec, memory = module.net.decoder, torch.randn(6, 2, TINY["d_model"])
    calls = []
    for name in ("_rollout_autograd", "_rollout_fast"):
        original = getattr(dec, name)
        setattr(dec, name, lambda m, s, original=original, name=name: calls.append(name) or original(m, s))
    dec.eval()
    with torch.no_grad():
        fast = dec.rollout_cached(memory, 12)
    slow = dec.rollout_cached(memory, 12)  # eval, but gradients on: the autograd loop
    dec.train()
    with torch.no_grad():
        dropped = dec.rollout_cached(memory, 12)  # training: dropout applies
    assert calls == ["_rollout_fast", "_rollout_autograd", "_rollout_autograd"]
    assert (fast - slow).abs().max() < 1e-5 and not torch.allclose(dropped, slow)


def test_ar_training_cached_loop_matches_naive_and_keeps_gradients():
    module = tiny("lane", "ar").train()  # dropout 0: the cached and naive loops compute the same thing
    x = batch(2)
    paths, grads = [], []
    for incremental in (True, False):
        module.net.incremental = incremental
        module.zero_grad()
        out = module(x, future=x.future).paths
        out[:, :, -1].sum().backward()
        paths.append(out.detach())
        grads.append(module.net.decoder.embed.weight.grad.clone())
    assert (paths[0] - paths[1]).abs().max() < 1e-4
    assert grads[0].abs().sum() > 0  # fed-back outputs carry gradient into the embedding
    assert torch.allclose(grads[0], grads[1], atol=1e-4)


@pytest.mark.parametrize("map_kind", ["none", "lane"])
def test_loss_is_alpha_mse_plus_one_minus_alpha_ce(map_kind):
    module = tiny(map_kind, alpha=0.3).eval()
    x = batch(4)
    out = module(x)
    loss, mse, ce, label = module.loss(out, x)
    if map_kind == "lane":
        want_label = x.lane_label
    else:
        ade = torch.stack(
            [torch.stack([(out.paths[b, k] - x.future[b]).norm(dim=-1).mean() for k in range(3)]) for b in range(4)]
        )
        want_label = ade.argmin(-1)
    assert torch.equal(label, want_label)
    chosen = torch.stack([out.paths[b, want_label[b]] for b in range(4)])
    want_mse = ((chosen - x.future) ** 2).mean()
    logp = out.logits.log_softmax(-1)
    want_ce = -torch.stack([logp[b, want_label[b]] for b in range(4)]).mean()
    assert torch.allclose(mse, want_mse) and torch.allclose(ce, want_ce)
    assert torch.allclose(loss, 0.3 * want_mse + 0.7 * want_ce)


@pytest.mark.parametrize("map_kind,decoding", [("lane", "ar"), ("map", "nar")])
def test_overfits_a_tiny_batch(map_kind, decoding):
    module = tiny(map_kind, decoding)
    x = batch(4)
    opt = torch.optim.Adam(module.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss, *_ = module.loss(module(x, future=x.future), x)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


def test_non_finite_loss_names_the_samples():
    module = tiny("lane")
    x = batch(3)
    x.lane_mask[:, 2] = False
    x.lane_label[:] = 2  # a label on a padded lane: infinite CE
    with pytest.raises(TrainingError, match=str(x.index[0].item())):
        module.model_step(x, "train")


def test_checkpoint_round_trip_and_predict(tmp_path):
    module = tiny("lane", "nar", dropout=0.1)
    loader = DataLoader([sample(seed=i) for i in range(8)], batch_size=4, collate_fn=Batch.collate)
    trainer = L.Trainer(
        max_steps=2,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=True,
        default_root_dir=tmp_path,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.fit(module, loader, loader)
    ckpt = trainer.checkpoint_callback.best_model_path
    assert ckpt
    loaded = MTPPModule.load_from_checkpoint(ckpt).eval()
    module.eval()
    x = batch(3)
    a, b = module(x), loaded(x)
    assert torch.equal(a.paths, b.paths) and torch.equal(a.probs, b.probs)
    assert loaded.hparams == module.hparams
    preds = trainer.predict(loaded, loader)
    assert preds[0]["paths"].shape == (4, 3, 12, 2) and preds[0]["index"].shape == (4,)
    results = trainer.test(loaded, loader, verbose=False)[0]
    assert {"test/ADE_1s", "test/FDE_6s", "test/minADE_3_6s", "test/lane_acc", "test/loss"} <= set(results)


def test_validation_logs_prediction_figures(tmp_path):
    from lightning.pytorch.loggers import TensorBoardLogger

    module = tiny("lane", "ar")
    loader = DataLoader([sample(seed=i) for i in range(4)], batch_size=4, collate_fn=Batch.collate)
    trainer = L.Trainer(
        max_epochs=1,
        accelerator="cpu",
        logger=TensorBoardLogger(tmp_path),
        num_sanity_val_steps=0,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.fit(module, loader, loader)
    events = list(Path(trainer.logger.log_dir).glob("events.out.tfevents.*"))
    assert events and any(b"val/predictions" in e.read_bytes() for e in events)


def test_bad_options_are_rejected():
    with pytest.raises(ValueError, match="decoding"):
        tiny(decoding="foo")
    with pytest.raises(ValueError, match="map_encoder"):
        tiny(map_kind="foo")
    with pytest.raises(ConfigError, match="alpha"):
        tiny(alpha=1.5)
