"""Benchmark CPU training: samples/s at batch 256 for every model (none, map, lane) x decoding (ar, nar) at the
paper's sizes, on real batches of a processed synthetic cache (MTPPDataModule); and the peak RSS of one epoch of
the train dataloader with augmentation (rotation + turn upsampling x6) on vs off. Each measurement runs in a
fresh process, so peak RSS (ru_maxrss) is its own high-water mark. The models are interleaved: every round
times each model once (the order reversed every other round, benchmarks/_timing.py), so load from other jobs
hits all alike; times are medians over rounds with the p10-p90 spread, and each model prints one RATIO line
against the first model run (`--models` / `--decodings` order).

    python benchmarks/bench_training.py [--scenes 8] [--rounds 3] [--steps 1] [--batch 256] [--models none map lane]
                                        [--threads N]
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import fields
from multiprocessing import get_context

from _timing import load, load_note, ratio_line, spread


def datamodule(root: str, scenes: int, batch: int, augment: bool):
    from mtpp.data.datamodule import MTPPDataModule

    source = {
        "_target_": "mtpp.sources.synthetic.SyntheticSource",
        "root": f"{root}/worlds",
        "world": {"scenes": scenes, "seed": 0},
    }
    return MTPPDataModule(
        source,
        cache_dir=f"{root}/cache",
        batch_size=batch,
        process_workers=1,
        rotation=augment,
        turn_upsampling=6 if augment else 1,
    )


def _maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def train_speed(
    root: str, scenes: int, batch: int, map_kind: str, decoding: str, steps: int, threads: int | None = None
) -> dict:
    import torch

    from mtpp.data.batch import Batch
    from mtpp.models import MTPPModule

    if threads:
        torch.set_num_threads(threads)

    dm = datamodule(root, scenes, batch, augment=True)
    dm.setup()
    loader = iter(dm.train_dataloader())
    batches = [next(loader) for _ in range(min(steps, len(dm.train_dataloader())))]
    while len(batches) < steps:  # a tiny cache: reuse batches
        batches.append(batches[len(batches) % len(batches)])
    warm = Batch(**{f.name: getattr(batches[0], f.name)[:16] for f in fields(Batch)})
    batches.insert(0, warm)  # step 0 (16 samples) warms up kernels and Adam state, untimed
    torch.manual_seed(0)
    module = MTPPModule(map_encoder=map_kind, decoding=decoding).train()  # paper sizes, cached rollout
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
    return {
        "b": len(batches[1]),
        "s": seconds,
        "peak": _maxrss_mib(),
        "before": rss_before,
        "threads": torch.get_num_threads(),
    }


def epoch_memory(root: str, scenes: int, batch: int, augment: bool) -> dict:
    dm = datamodule(root, scenes, batch, augment)
    dm.setup()
    rss_setup = _maxrss_mib()
    start, n = time.perf_counter(), 0
    for x in dm.train_dataloader():
        n += len(x)
    return {
        "samples": n,
        "rows": len(dm.rows["train"]),
        "s": time.perf_counter() - start,
        "setup": rss_setup,
        "peak": _maxrss_mib(),
    }


def in_subprocess(fn, *args):
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=8, help="scenes of the generated world")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=1, help="timed optimizer steps (full batches) after a warm-up")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds (one fresh process per model each)")
    parser.add_argument("--models", nargs="+", default=["none", "map", "lane"])
    parser.add_argument("--decodings", nargs="+", default=["ar", "nar"])
    parser.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's, one per core)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as root:
        t0 = time.perf_counter()
        dm = datamodule(root, args.scenes, args.batch, augment=True)
        dm.prepare_data()
        dm.setup()
        print(
            f"world of {args.scenes} scenes generated and processed in {time.perf_counter() - t0:.0f} s; "
            f"samples per split {dm.split_sizes()}; batches from MTPPDataModule.train_dataloader (augmented); "
            f"{load_note()}"
        )
        del dm
        runs = [(m, d) for m in args.models for d in args.decodings]
        times: dict[tuple, list[float]] = {r: [] for r in runs}
        peak: dict[tuple, float] = {r: 0.0 for r in runs}
        before = load()
        for i in range(args.rounds):
            for run in runs if i % 2 == 0 else reversed(runs):
                r = in_subprocess(train_speed, root, args.scenes, args.batch, *run, args.steps, args.threads)
                times[run].append(r["s"])
                peak[run] = max(peak[run], r["peak"])
        after = load()
        base = runs[0]
        label = {run: "/".join(run) for run in runs}
        print(
            f"\n{'model':<10} {'samples/s':>10} {'ms/batch [p10-p90]':>22} {'peak RSS MiB':>13} "
            f"{'ratio vs ' + label[base]:>17}"
        )
        lines = []
        for run in runs:
            med, lo, hi = spread(times[run])
            ratio = spread([b / t for b, t in zip(times[base], times[run])])[0]
            print(
                f"{label[run]:<10} {r['b'] / med:>10.0f} {f'{med * 1e3:.0f} [{lo * 1e3:.0f}-{hi * 1e3:.0f}]':>22} "
                f"{peak[run]:>13.0f} {ratio:>17.2f}"
            )
            if run != base:
                lines.append(
                    ratio_line(
                        f"training batch={r['b']} samples/s",
                        "-".join(run),
                        "-".join(base),
                        times[base],
                        times[run],
                        before,
                        after,
                    )
                )
        print(
            f"(batch {r['b']}, {args.steps} timed step(s) after a 16-sample warm-up step per process, "
            f"{args.rounds} interleaved rounds, torch threads {r['threads']})"
        )
        print(
            f"\n{'train epoch':<22} {'dataset rows':>12} {'samples':>8} {'samples/s':>10} {'RSS setup MiB':>14} "
            f"{'peak RSS MiB':>13}"
        )
        res = {}
        for augment in (False, True):
            r = res[augment] = in_subprocess(epoch_memory, root, args.scenes, args.batch, augment)
            name = "augmentation on" if augment else "augmentation off"
            print(
                f"{name:<22} {r['rows']:>12} {r['samples']:>8} {r['samples'] / r['s']:>10.0f} {r['setup']:>14.0f} "
                f"{r['peak']:>13.0f}"
            )
        grow = res[True]["samples"] / res[False]["samples"]
        mem = res[True]["peak"] / res[False]["peak"]
        print(
            f"augmentation: {grow:.2f}x samples per epoch, {mem:.2f}x peak RSS "
            f"({'does not multiply' if mem < 1.2 else 'GROWS'})"
        )
        print("\n".join(lines))


if __name__ == "__main__":
    main()
