"""Benchmark how the data step's cost grows with the dataset: worlds of `--scenes` sizes (600 is about
nuScenes-trainval's size) from the project's generator with its default parameters, then per stage, each in a
fresh process: world generation (`ensure_world`), devkit loading (`NuScenesSource(...)`, the `NuScenes` tables),
lane processing + cache writing (what `MTPPDataModule.prepare_data` runs: the source, then `build_cache` with
`--workers` processes; the writer runs in the parent while the workers process the next scenes), and the cache
writer alone (the finished cache's arrays replayed scene by scene through it, checked byte-identical to the cache
it wrote). Each stage reports its wall time, its peak RSS (ru_maxrss of the stage's process and of
its largest worker) and the peak PSS of its whole process tree (sampled every 0.2 s: shared pages counted once,
the memory the machine needs), and the sizes on disk. Then the training data loading: samples/s of
`MTPPDataModule.train_dataloader()` alone (augmented, no model) with 0 and 2 workers, beside one paper-sized
lane/AR model's training samples/s (bench_training.train_speed, with 1 and with 2 torch threads: the faster is
the baseline, since 2 threads stall on a busy machine, see benchmarks/README.md). Prints the growth exponent k of
time ~ scenes^k (log-log least squares over the sizes) per stage, and of peak memory, one RATIO line (loader
samples/s over the model's, both measured in this run) per worker count, and the targets of issue 27.

    python benchmarks/bench_scale.py [--scenes 60 200 600] [--out /tmp/mtpp-scale] [--workers 2]
                                     [--loader-batches 80] [--train-steps 3] [--reuse]
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import resource
import shutil
import threading
import time
from pathlib import Path

import numpy as np
from _timing import load, load_note, ratio_line
from bench_training import datamodule, in_subprocess, train_speed

TARGET_MINUTES, TARGET_GIB, TARGET_K, TARGET_LOADER = 15.0, 8.0, 1.1, 5.0  # issue 27's targets at 600 scenes


def _pss_mib(pid: int) -> float:
    """Proportional set size of one process (its shared pages split among their users), MiB; 0 if it is gone."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _tree(pid: int) -> list[int]:
    """pid and all its descendants."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*/children"):
            try:
                todo.extend(int(c) for c in task.read_text().split())
            except OSError:
                continue
    return out


class TreePeak:
    """Samples the PSS of this process and its descendants (fork pools, DataLoader workers) in a thread."""

    def __init__(self, every: float = 0.2):
        self.every, self.peak, self._stop = every, 0.0, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, sum(_pss_mib(p) for p in _tree(os.getpid())))
            self._stop.wait(self.every)

    def __enter__(self) -> TreePeak:
        self._thread.start()
        return self

    def __exit__(self, *_exc) -> None:
        self._stop.set()
        self._thread.join()


def _rss() -> dict:
    """Peak RSS (MiB) of this process and of its largest finished child (the stage's workers)."""
    return {
        "rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_workers": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
    }


def _mib(folder: Path) -> float:
    return sum(f.stat().st_size for f in Path(folder).rglob("*") if f.is_file()) / 2**20


def world_stage(out: str, scenes: int, reuse: bool) -> dict:
    from mtpp.world import ensure_world, world_folder

    if not reuse:
        shutil.rmtree(world_folder(Path(out) / "worlds", scenes=scenes, seed=0), ignore_errors=True)
    with TreePeak() as peak:
        start = time.perf_counter()
        root = ensure_world(Path(out) / "worlds", scenes=scenes, seed=0)
        seconds = time.perf_counter() - start
    return {"s": seconds, "pss": peak.peak, **_rss(), "disk": _mib(root), "dataroot": str(root)}


def load_stage(dataroot: str) -> dict:
    from mtpp.sources.nusc import NuScenesSource

    with TreePeak() as peak:
        start = time.perf_counter()
        source = NuScenesSource(dataroot)
        seconds = time.perf_counter() - start
    return {"s": seconds, "pss": peak.peak, **_rss(), "tables": len(source.nusc.sample_annotation)}


def process_stage(out: str, scenes: int, workers: int) -> dict:
    """prepare_data's body: instantiate the source (devkit loading, timed apart), then build_cache."""
    from hydra.utils import instantiate

    from mtpp.data.cache import SampleCache, build_cache, input_fingerprint

    dm = datamodule(out, scenes, 256, augment=True)
    shutil.rmtree(dm.cache_folder, ignore_errors=True)  # the world was regenerated: its cache is stale
    with TreePeak() as peak:
        start = time.perf_counter()
        source = instantiate(dm.source_cfg)
        loaded = time.perf_counter()
        folder = build_cache(
            source.scenes(),
            dm.process,
            dm.cache_folder,
            source=dm.source_cfg,
            num_workers=workers,
            total=len(source),
            inputs=input_fingerprint(dm.source_cfg),
        )
        seconds = time.perf_counter() - loaded
    return {
        "s": seconds,
        "load_s": loaded - start,
        "pss": peak.peak,
        **_rss(),
        "disk": _mib(folder),
        "samples": len(SampleCache(folder)),
        "folder": str(folder),
    }


def write_stage(folder: str) -> dict:
    """The cache writer alone (`mtpp.data.cache._RowStream`, what build_cache writes every array with): the
    finished cache's rows replayed scene by scene into a scratch folder, which must equal the cache byte for byte.
    Its time includes reading the rows back (from the page cache: the cache was just written)."""
    from mtpp.data.cache import SampleCache, _RowStream

    cache = SampleCache(Path(folder))
    scene = np.asarray(cache.arrays["scene"])
    cuts = [0, *(np.flatnonzero(np.diff(scene)) + 1).tolist(), len(scene)]  # rows of one scene are contiguous
    scratch = Path(folder).parent / "write-replay"
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir()
    with TreePeak() as peak:
        start = time.perf_counter()
        streams = {k: _RowStream(scratch / f"{k}.npy") for k in cache.arrays}
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            for k, stream in streams.items():
                stream.append(np.asarray(cache.arrays[k][lo:hi]))
        for stream in streams.values():
            stream.finish()
        seconds = time.perf_counter() - start
    same = all(filecmp.cmp(scratch / f"{k}.npy", Path(folder) / f"{k}.npy", shallow=False) for k in streams)
    disk = _mib(scratch)
    shutil.rmtree(scratch)
    if not same:
        raise SystemExit(f"the replayed cache arrays differ from {folder}")
    return {"s": seconds, "pss": peak.peak, **_rss(), "disk": disk, "scenes": len(cuts) - 1}


def loader_stage(out: str, scenes: int, workers: int, batches: int) -> dict:
    """samples/s of the augmented train DataLoader alone, after its first batch (worker start-up excluded). The
    epoch is cut to about `batches` + 1 batches by `max_train_samples` (rows drawn over the whole cache) and run to
    its end: workers dropped mid-epoch abort in a spawned process ("terminate called without an active
    exception")."""
    dm = datamodule(out, scenes, 256, augment=True)
    dm.num_workers, dm.max_train_samples = workers, int((batches + 1) * 256 / 1.25)  # turns x6: ~1.25x the rows
    dm.setup()
    with TreePeak() as peak:
        it = iter(dm.train_dataloader())
        next(it)
        start, n = time.perf_counter(), 0
        for x in it:
            n += len(x)
        seconds = time.perf_counter() - start
    return {"s": seconds, "samples": n, "rate": n / seconds, "pss": peak.peak, **_rss()}


def stage(fn, *args) -> dict:
    """fn(*args) in a fresh process; adds the 1-minute load average before and after."""
    before = load()
    return {**in_subprocess(fn, *args), "load": (before, load())}


def exponent(sizes: list[int], values: list[float]) -> float:
    """k of value ~ sizes^k, least squares in log-log (nan for fewer than 2 sizes)."""
    if len(sizes) < 2:
        return float("nan")
    return float(np.polyfit(np.log(sizes), np.log(values), 1)[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, nargs="+", default=[60, 200, 600], help="world sizes (scenes)")
    parser.add_argument("--out", default="/tmp/mtpp-scale", help="folder of the worlds and caches (kept)")
    parser.add_argument("--workers", type=int, default=2, help="build_cache processes (data.process_workers)")
    parser.add_argument("--loader-batches", type=int, default=80, help="timed DataLoader batches of 256")
    parser.add_argument("--train-steps", type=int, default=3, help="timed lane/AR optimizer steps of 256")
    parser.add_argument("--reuse", action="store_true", help="keep existing worlds (their generation is not timed)")
    args = parser.parse_args()
    os.environ.setdefault("TQDM_DISABLE", "1")  # no progress bars in the log (the stages inherit it)
    out = Path(args.out)
    sizes = sorted(args.scenes)
    print(f"{load_note()}; out {out}")
    rows: dict[int, dict] = {}
    for n in sizes:  # the parent imports no mtpp: a child's ru_maxrss starts at its parent's RSS at the fork
        r = rows[n] = {"world": stage(world_stage, str(out), n, args.reuse)}
        r["load"] = stage(load_stage, r["world"]["dataroot"])
        r["process"] = stage(process_stage, str(out), n, args.workers)
        r["write"] = stage(write_stage, r["process"]["folder"])
        for w in (0, 2):
            r[f"loader{w}"] = stage(loader_stage, str(out), n, w, args.loader_batches)
        print(
            f"{n} scenes: world {r['world']['s']:.0f} s, devkit {r['load']['s']:.0f} s, process+write "
            f"{r['process']['s']:.0f} s (writer alone {r['write']['s']:.1f} s), {r['process']['samples']} samples "
            f"({load_note()})",
            flush=True,
        )
    trains = {t: stage(train_speed, str(out), sizes[0], 256, "lane", "ar", args.train_steps, t) for t in (1, 2)}
    train = max(trains.values(), key=lambda r: r["b"] / r["s"])  # the baseline: the faster thread count
    model_rate = train["b"] / train["s"]

    stages = (
        ("world", "world generation"),
        ("load", "devkit loading"),
        ("process", "lanes + cache write"),
        ("write", "cache write alone"),
    )
    print(
        f"\n{'stage':<20} {'scenes':>6} {'wall s':>8} {'s/scene':>8} {'peak RSS MiB':>13} {'worker RSS':>11} "
        f"{'tree PSS MiB':>13} {'disk MiB':>9} {'load':>9}"
    )
    for key, name in stages:
        for n in sizes:
            s = rows[n][key]
            disk = f"{s['disk']:.0f}" if "disk" in s else "-"
            print(
                f"{name:<20} {n:>6} {s['s']:>8.1f} {s['s'] / n:>8.2f} {s['rss']:>13.0f} {s['rss_workers']:>11.0f} "
                f"{s['pss']:>13.0f} {disk:>9} {'{:.1f}-{:.1f}'.format(*s['load']):>9}"
            )
    print(f"\n{'growth exponent k':<20} {'time':>6} {'peak RSS':>9} {'tree PSS':>9}  (x ~ scenes^k, {sizes})")
    ks = {}
    for key, name in stages:
        ks[key] = [exponent(sizes, [rows[n][key][m] for n in sizes]) for m in ("s", "rss", "pss")]
        print(f"{name:<20} {ks[key][0]:>6.2f} {ks[key][1]:>9.2f} {ks[key][2]:>9.2f}")

    print(f"\n{'train DataLoader':<20} {'scenes':>6} {'workers':>7} {'samples':>8} {'samples/s':>10} {'tree PSS':>9}")
    for n in sizes:
        for w in (0, 2):
            s = rows[n][f"loader{w}"]
            print(f"{'augmented, no model':<20} {n:>6} {w:>7} {s['samples']:>8} {s['rate']:>10.0f} {s['pss']:>9.0f}")
    for t, r in trains.items():
        print(
            f"model lane/ar, paper sizes, batch {r['b']}, torch threads {t}: {r['b'] / r['s']:.0f} training "
            f"samples/s ({args.train_steps} step(s), peak RSS {r['peak']:.0f} MiB, load "
            f"{r['load'][0]:.1f}-{r['load'][1]:.1f}){'  <- baseline' if r is train else ''}"
        )

    big = rows[sizes[-1]]
    minutes = (big["process"]["load_s"] + big["process"]["s"]) / 60
    peak_key = max(("world", "load", "process", "write"), key=lambda k: max(big[k]["pss"], big[k]["rss"]))
    gib = max(big[peak_key]["pss"], big[peak_key]["rss"]) / 1024
    best = max((0, 2), key=lambda w: big[f"loader{w}"]["rate"])
    loader = big[f"loader{best}"]["rate"] / model_rate
    worst = max((key for key, _ in stages), key=lambda key: ks[key][0])
    print(
        f"\ntargets at {sizes[-1]} scenes on {len(os.sched_getaffinity(0))} cores:\n"
        f"  processing (devkit loading + lanes + cache write) {minutes:.1f} min <= {TARGET_MINUTES:.0f}: "
        f"{'met' if minutes <= TARGET_MINUTES else 'MISSED'} (world generation adds {big['world']['s'] / 60:.1f})\n"
        f"  peak memory {gib:.2f} GiB (the larger of the stage process's RSS and its tree's PSS; stage "
        f"{peak_key}) <= {TARGET_GIB:.0f}: {'met' if gib <= TARGET_GIB else 'MISSED'}\n"
        f"  largest time exponent {ks[worst][0]:.2f} ({worst}) <= {TARGET_K}: "
        f"{'met' if ks[worst][0] <= TARGET_K else 'MISSED'}\n"
        f"  DataLoader ({best} workers) {loader:.1f}x the model's training samples/s >= {TARGET_LOADER:.0f}x: "
        f"{'met' if loader >= TARGET_LOADER else 'MISSED'}\n"
    )
    for n in sizes:  # x = model s/sample over loader s/sample = loader samples/s over the model's
        for w in (0, 2):
            s = rows[n][f"loader{w}"]
            print(
                ratio_line(
                    f"train-throughput scenes={n} samples/s",
                    f"loader-{w}-workers",
                    "model-lane-ar",
                    [1 / model_rate],
                    [1 / s["rate"]],
                    min(s["load"][0], train["load"][0]),
                    max(s["load"][1], train["load"][1]),
                )
            )
    (out / "bench_scale.json").write_text(json.dumps({"rows": rows, "train": trains, "k": ks}, indent=1))


if __name__ == "__main__":
    main()
