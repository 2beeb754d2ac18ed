"""Benchmark MTPP inference: naive auto-regressive rollout (re-runs the growing target every step) vs the
key/value-cached rollout, at batch 1 and 256; checks they agree; optionally measures training throughput
and exports the inference network with torch.export.

    python benchmarks/bench_decoding.py [--map lane] [--batches 1 256] [--train] [--export out.pt2]
"""
from __future__ import annotations

import argparse
import time

import torch

from mtpp.predictor import ExportableNet
from mtpp.data.batch import Batch
from mtpp.models import MTPPModule, MTPPNet


def random_batch(b: int, device: torch.device, history: int = 5, raster: int = 64) -> Batch:
    mask = torch.ones(b, 3, dtype=torch.bool)
    mask[::2, 2] = False
    return Batch(history=torch.randn(b, history, 2), features=torch.randn(b, history, 6),
                 future=torch.randn(b, 12, 2).cumsum(1), lanes=torch.randn(b, 3, 18, 2).cumsum(2),
                 lane_mask=mask, lane_label=torch.zeros(b, dtype=torch.long), raster=torch.rand(b, 1, raster, raster),
                 origin=torch.zeros(b, 2, dtype=torch.float64), rotation=torch.zeros(b, dtype=torch.float64),
                 index=torch.arange(b)).to(device)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


@torch.inference_mode()
def time_rollout(net: MTPPNet, x: Batch, incremental: bool, repeats: int) -> tuple[float, torch.Tensor]:
    net.incremental = incremental
    args = (x.features, x.lanes, x.lane_mask, x.raster)
    out = net(*args).paths  # warm-up
    sync(x.history.device)
    start = time.perf_counter()
    for _ in range(repeats):
        net(*args)
    sync(x.history.device)
    return (time.perf_counter() - start) / repeats, out


def bench_inference(net: MTPPNet, sizes: list[int], device: torch.device) -> None:
    print(f"{'batch':>6} {'naive ms':>10} {'cached ms':>10} {'naive smp/s':>12} {'cached smp/s':>13} "
          f"{'ratio':>6} {'max|diff|':>10}")
    for b in sizes:
        x = random_batch(b, device)
        repeats = 20 if b <= 16 else 3
        t_naive, naive = time_rollout(net, x, False, repeats)
        t_fast, fast = time_rollout(net, x, True, repeats)
        diff = (naive - fast).abs().max().item()
        print(f"{b:>6} {t_naive * 1e3:>10.1f} {t_fast * 1e3:>10.1f} {b / t_naive:>12.0f} {b / t_fast:>13.0f} "
              f"{t_naive / t_fast:>6.2f} {diff:>10.2e}")
        if diff >= 1e-4:
            raise SystemExit(f"cached rollout differs from the naive one by {diff:.2e} at batch {b}")


def bench_training(map_kind: str, b: int, steps: int, device: torch.device) -> None:
    for decoding, incremental in (("ar", True), ("ar", False), ("nar", True)):
        module = MTPPModule(map_kind, decoding, incremental=incremental).to(device).train()
        opt = torch.optim.Adam(module.parameters(), lr=5e-4)
        x = random_batch(b, device)
        for i in range(steps + 1):
            if i == 1:  # first step is warm-up
                sync(device)
                start = time.perf_counter()
            loss, *_ = module.loss(module(x, future=x.future), x)
            opt.zero_grad()
            loss.backward()
            opt.step()
        sync(device)
        elapsed = (time.perf_counter() - start) / steps
        loop = "" if decoding == "nar" else " cached" if incremental else " naive"
        print(f"train {map_kind}/{decoding}{loop}: batch {b}, {elapsed * 1e3:.0f} ms/step, {b / elapsed:.0f} samples/s")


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
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--train", action="store_true", help="also time training steps (AR and NAR)")
    parser.add_argument("--train-batch", type=int, default=256)
    parser.add_argument("--train-steps", type=int, default=3)
    parser.add_argument("--export", metavar="PATH", help="torch.export the inference network to PATH (.pt2)")
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    net = MTPPNet(args.map).to(device).eval()  # paper sizes
    print(f"device {device}, threads {torch.get_num_threads()}, map {args.map}, "
          f"{sum(p.numel() for p in net.parameters())} parameters, 12 steps x 3 paths")
    bench_inference(net, args.batches, device)
    if args.train:
        bench_training(args.map, args.train_batch, args.train_steps, device)
    if args.export:
        export(net, args.export, device)


if __name__ == "__main__":
    main()
