"""Benchmark MTPP decoding: the naive auto-regressive rollout (re-runs the growing target every step) vs the
key/value-cached rollout, at the paper's sizes, batch 1 and 256, called alternately (benchmarks/_timing.py);
checks that both give the same paths (to 1e-5 m). Two comparisons per batch: the whole network forward (what
`Predictor` runs, under no_grad) and the decoder's rollout alone (same memory). Optionally training steps
(AR cached / AR naive / NAR, interleaved) and a torch.export round trip.

    python benchmarks/bench_decoding.py [--map lane] [--batches 1 256] [--rounds N] [--threads 2] [--train]
                                        [--export out.pt2]
"""

from __future__ import annotations

import argparse

import torch
from _timing import interleave, load, load_note, ms, paired_ratios, ratio_line, spread

from mtpp.data.batch import Batch
from mtpp.models import MTPPModule, MTPPNet
from mtpp.predictor import ExportableNet

TOLERANCE = 1e-5  # m: cached and naive paths must agree to this


def random_batch(b: int, device: torch.device, history: int = 5, raster: int = 64) -> Batch:
    mask = torch.ones(b, 3, dtype=torch.bool)
    mask[::2, 2] = False
    return Batch(
        history=torch.randn(b, history, 2),
        features=torch.randn(b, history, 6),
        future=torch.randn(b, 12, 2).cumsum(1),
        lanes=torch.randn(b, 3, 18, 2).cumsum(2),
        lane_mask=mask,
        lane_label=torch.zeros(b, dtype=torch.long),
        raster=torch.rand(b, 1, raster, raster),
        origin=torch.zeros(b, 2, dtype=torch.float64),
        rotation=torch.zeros(b, dtype=torch.float64),
        index=torch.arange(b),
    ).to(device)


def synced(fn, device: torch.device):
    def call():
        out = fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        return out

    return call


@torch.no_grad()
def bench_inference(net: MTPPNet, sizes: list[int], rounds: int | None, device: torch.device) -> list[str]:
    """Network forward and rollout alone, naive vs cached, per batch size; returns the RATIO lines."""
    print(
        f"{'what':<8} {'batch':>5} {'naive ms [p10-p90]':>22} {'cached ms [p10-p90]':>22} "
        f"{'cached smp/s':>12} {'ratio [p10-p90]':>18} {'max|diff| m':>11}"
    )
    lines, steps = [], net.future_steps
    for b in sizes:
        x = random_batch(b, device)
        args = (x.features, x.lanes, x.lane_mask, x.raster)
        d = net.decoder.embed.out_features
        memory = torch.randn(b * net.num_paths, 2, d, device=device)  # (B*K, 2, D) the decoder's memory tokens

        def network(incremental: bool, args=args):
            def call():
                net.incremental = incremental
                return net(*args).paths

            return synced(call, device)

        cases = {
            "network": {"naive": network(False), "cached": network(True)},
            "rollout": {
                "naive": synced(lambda m=memory: net.decoder.rollout_naive(m, steps), device),
                "cached": synced(lambda m=memory: net.decoder.rollout_cached(m, steps), device),
            },
        }
        n = rounds or (100 if b <= 16 else 9)
        for what, fns in cases.items():
            diff = (fns["naive"]() - fns["cached"]()).abs().max().item()
            if diff >= TOLERANCE:
                raise SystemExit(f"{what}: cached rollout differs from the naive one by {diff:.2e} m at batch {b}")
            before = load()
            t = interleave(fns, n)
            after = load()
            med, lo, hi = spread(paired_ratios(t["naive"], t["cached"]))
            print(
                f"{what:<8} {b:>5} {ms(t['naive']):>22} {ms(t['cached']):>22} "
                f"{b / spread(t['cached'])[0]:>12.0f} {f'{med:.2f} [{lo:.2f}-{hi:.2f}]':>18} {diff:>11.1e}"
            )
            lines.append(
                ratio_line(f"decoding {what} batch={b}", "cached", "naive", t["naive"], t["cached"], before, after)
            )
    net.incremental = True
    return lines


def bench_training(map_kind: str, b: int, rounds: int, device: torch.device) -> list[str]:
    """One optimizer step per round for AR (cached loop), AR (naive loop) and NAR, interleaved."""
    x = random_batch(b, device)
    fns = {}
    for name, decoding, incremental in (("ar-cached", "ar", True), ("ar-naive", "ar", False), ("nar", "nar", True)):
        torch.manual_seed(0)
        module = MTPPModule(map_encoder=map_kind, decoding=decoding, incremental=incremental).to(device).train()
        opt = torch.optim.Adam(module.parameters(), lr=5e-4)

        def step(module=module, opt=opt):
            loss, *_ = module.loss(module(x, future=x.future), x)
            opt.zero_grad()
            loss.backward()
            opt.step()

        fns[name] = synced(step, device)
    before = load()
    t = interleave(fns, rounds)  # the warm-up step also builds Adam's state
    after = load()
    for name in fns:
        print(f"train {map_kind}/{name}: batch {b}, {ms(t[name])} ms/step, {b / spread(t[name])[0]:.0f} samples/s")
    return [
        ratio_line(
            f"training {map_kind} batch={b}", "ar-cached", "ar-naive", t["ar-naive"], t["ar-cached"], before, after
        )
    ]


def export(net: MTPPNet, path: str, device: torch.device) -> None:
    net.incremental = True
    model = ExportableNet(net).eval()
    x = random_batch(8, device)
    args = (x.features, x.lanes, x.lane_mask, x.raster)
    batch = torch.export.Dim("batch", min=2, max=4096)
    shapes = ({0: batch}, {0: batch}, {0: batch}, {0: batch})
    with torch.no_grad():
        program = torch.export.export(model, args, dynamic_shapes=shapes)
    torch.export.save(program, path)
    loaded = torch.export.load(path).module()
    y = random_batch(32, device)
    with torch.no_grad():
        want = model(y.features, y.lanes, y.lane_mask, y.raster)
        got = loaded(y.features, y.lanes, y.lane_mask, y.raster)
    diff = max((a - b).abs().max().item() for a, b in zip(want, got))
    print(f"torch.export: saved {path}; reloaded program on a batch of 32 differs by {diff:.2e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", default="lane", choices=["none", "map", "lane"])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 256])
    parser.add_argument("--rounds", type=int, help="calls per method (default 100 at batch <= 16, else 9)")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (the paper-size CPU figure: 2)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--train", action="store_true", help="also time training steps (AR cached/naive, NAR)")
    parser.add_argument("--train-batch", type=int, default=256)
    parser.add_argument("--train-rounds", type=int, default=3)
    parser.add_argument("--export", metavar="PATH", help="torch.export the inference network to PATH (.pt2)")
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = MTPPNet(map_encoder=args.map).to(device).eval()  # paper sizes
    print(
        f"device {device}, threads {torch.get_num_threads()}, {load_note()}; map {args.map}, "
        f"{sum(p.numel() for p in net.parameters())} parameters, "
        f"{net.future_steps} steps x {net.num_paths} paths; times: median [p10-p90] over interleaved calls"
    )
    lines = bench_inference(net, args.batches, args.rounds, device)
    if args.train:
        lines += bench_training(args.map, args.train_batch, args.train_rounds, device)
    if args.export:
        export(net, args.export, device)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
