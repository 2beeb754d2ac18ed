"""Benchmark CPU training: samples/s at batch 256 for every model (none, map, lane) x decoding (ar, nar) at the
paper's sizes, on real batches of a processed synthetic cache (MTPPDataModule); and the peak RSS of one epoch of
the train dataloader with augmentation (rotation + turn upsampling x6) on vs off. Each measurement runs in a
fresh process, so peak RSS (ru_maxrss) is its own high-water mark.

    python benchmarks/bench_training.py [--scenes 8] [--steps 1] [--batch 256] [--models none map lane]
"""
from __future__ import annotations

import argparse
import resource
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import fields
from multiprocessing import get_context
from pathlib import Path


def datamodule(root: str, scenes: int, batch: int, augment: bool):
    from mtpp.data.datamodule import MTPPDataModule

    source = {"_target_": "mtpp.sources.synthetic.SyntheticSource", "root": f"{root}/worlds",
              "world": {"scenes": scenes, "seed": 0}}
    return MTPPDataModule(source, cache_dir=f"{root}/cache", batch_size=batch, process_workers=1,
                          rotation=augment, turn_upsampling=6 if augment else 1)


def _maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def train_speed(root: str, scenes: int, batch: int, map_kind: str, decoding: str, steps: int) -> dict:
    import torch

    from mtpp.data.batch import Batch
    from mtpp.models import MTPPModule

    dm = datamodule(root, scenes, batch, augment=True)
    dm.setup()
    loader = iter(dm.train_dataloader())
    batches = [next(loader) for _ in range(min(steps, len(dm.train_dataloader())))]
    while len(batches) < steps:  # a tiny cache: reuse batches
        batches.append(batches[len(batches) % len(batches)])
    warm = Batch(**{f.name: getattr(batches[0], f.name)[:16] for f in fields(Batch)})
    batches.insert(0, warm)  # step 0 (16 samples) warms up kernels and Adam state, untimed
    torch.manual_seed(0)
    module = MTPPModule(map_kind, decoding).train()  # paper sizes, cached rollout
    opt = torch.optim.Adam(module.parameters(), lr=5e-4)
    rss_before = _maxrss_mib()
    for i, x in enumerate(batches):
        if i == 1:
            start = time.perf_counter()
        loss, *_ = module.loss(module(x, future=x.future), x)
        opt.zero_grad()
        loss.backward()
        opt.step()
    seconds = (time.perf_counter() - start) / steps
    return {"b": len(batches[1]), "s": seconds, "peak": _maxrss_mib(), "before": rss_before,
            "threads": torch.get_num_threads()}


def epoch_memory(root: str, scenes: int, batch: int, augment: bool) -> dict:
    dm = datamodule(root, scenes, batch, augment)
    dm.setup()
    rss_setup = _maxrss_mib()
    start, n = time.perf_counter(), 0
    for x in dm.train_dataloader():
        n += len(x)
    return {"samples": n, "rows": len(dm.rows["train"]), "s": time.perf_counter() - start,
            "setup": rss_setup, "peak": _maxrss_mib()}


def in_subprocess(fn, *args):
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=8, help="scenes of the generated world")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=1, help="timed optimizer steps (full batches) after a warm-up")
    parser.add_argument("--models", nargs="+", default=["none", "map", "lane"])
    parser.add_argument("--decodings", nargs="+", default=["ar", "nar"])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as root:
        t0 = time.perf_counter()
        dm = datamodule(root, args.scenes, args.batch, augment=True)
        dm.prepare_data()
        dm.setup()
        print(f"world of {args.scenes} scenes generated and processed in {time.perf_counter() - t0:.0f} s; "
              f"samples per split {dm.split_sizes()}; batches from MTPPDataModule.train_dataloader (augmented)")
        del dm
        print(f"\n{'model':<10} {'samples/s':>10} {'ms/batch':>9} {'peak RSS MiB':>13} {'ratio vs none/ar':>17}")
        base = None
        for map_kind in args.models:
            for decoding in args.decodings:
                r = in_subprocess(train_speed, root, args.scenes, args.batch, map_kind, decoding, args.steps)
                rate = r["b"] / r["s"]
                base = base or rate
                print(f"{map_kind + '/' + decoding:<10} {rate:>10.0f} {r['s'] * 1e3:>9.0f} {r['peak']:>13.0f} "
                      f"{rate / base:>17.2f}")
        print(f"(batch {r['b']}, {args.steps} timed step(s) after a 16-sample warm-up step, torch threads {r['threads']})")
        print(f"\n{'train epoch':<22} {'dataset rows':>12} {'samples':>8} {'samples/s':>10} {'RSS setup MiB':>14} "
              f"{'peak RSS MiB':>13}")
        res = {}
        for augment in (False, True):
            r = res[augment] = in_subprocess(epoch_memory, root, args.scenes, args.batch, augment)
            name = "augmentation on" if augment else "augmentation off"
            print(f"{name:<22} {r['rows']:>12} {r['samples']:>8} {r['samples'] / r['s']:>10.0f} {r['setup']:>14.0f} "
                  f"{r['peak']:>13.0f}")
        grow = res[True]["samples"] / res[False]["samples"]
        mem = res[True]["peak"] / res[False]["peak"]
        print(f"augmentation: {grow:.2f}x samples per epoch, {mem:.2f}x peak RSS "
              f"({'does not multiply' if mem < 1.2 else 'GROWS'})")


if __name__ == "__main__":
    main()
