"""Benchmark the cost of Trajectron++'s map (`--map`, int_ee_me) against int_ee on the same samples: one training
iteration (batch elements, the package's collate, which crops the map patches, forward, backward, Adam step) and a
most-likely prediction of a batch, the two configurations interleaved call by call (benchmarks/_timing.py), medians
with the p10-p90 spread, one RATIO line each (int_ee/int_ee_me: how many times an int_ee iteration fits in one with
the map). The once-per-scene raster build is timed apart. Weights are untrained, which does not change the cost.

    python benchmarks/bench_trajectron_map.py [--rounds 8] [--threads 1] [--batch 256] [data overrides]

Without data overrides it runs on the tests' 3-scene tiny world, generated into a temporary folder (~2 min).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from _timing import interleave, load, load_note, ms, ratio_line

TINY_WORLD = dict(scenes=3, seed=1, grid=(4, 3), missing_connectors=0.1)  # tests/conftest.py


def tiny_world_overrides(folder: Path) -> list[str]:
    from mtpp.world import ensure_world

    root = ensure_world(folder / "worlds", **TINY_WORLD)
    return [f"paths.data_dir={folder / 'data'}", "data=nuscenes", f"data.dataroot={root}", "data.process_workers=1"]


def main() -> None:
    import torch

    from mtpp.baselines.trajectron import compat
    from mtpp.baselines.trajectron.config import hyperparams
    from mtpp.baselines.trajectron.dataset import SampleIndex, TrajectronDataset
    from mtpp.baselines.trajectron.fit import build_model, make_optimizer, most_likely
    from mtpp.baselines.trajectron.shared_samples import load_samples

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=8, help="interleaved rounds per comparison")
    p.add_argument("--threads", type=int, default=1, help="torch threads for both")
    p.add_argument("--batch", type=int, default=256, help="samples per training iteration and per prediction")
    args, overrides = p.parse_known_args()
    torch.set_num_threads(args.threads)
    tmp = tempfile.TemporaryDirectory(prefix="bench-tppmap-")
    overrides = overrides or tiny_world_overrides(Path(tmp.name))
    t0 = time.perf_counter()
    samples = load_samples(overrides, splits=("train",))
    tt = compat.load()
    parts = {}
    for name, with_map in (("int_ee", False), ("int_ee_me", True)):
        hp = hyperparams(map=with_map, batch_size=args.batch)
        t1 = time.perf_counter()
        index = SampleIndex(tt, samples, samples.splits["train"], hp, augment=True)
        built = time.perf_counter() - t1
        torch.manual_seed(0)
        model, registrar = build_model(tt, index.env, hp, "cpu")
        opt, _ = make_optimizer(registrar, hp)
        parts[name] = (hp, index, model, registrar, opt, built)
    n_scenes = len(parts["int_ee"][1].env.scenes)
    sizes = [s.map["VEHICLE"].data.shape for s in parts["int_ee_me"][1].env.scenes]
    print(
        f"set up in {time.perf_counter() - t0:.0f} s: {len(samples.splits['train'])} train samples in {n_scenes} "
        f"scenes of `{' '.join(overrides)}`; torch threads {torch.get_num_threads()}; {load_note()}\n"
        f"index build (scene conversion, graphs, rotations) {parts['int_ee'][5]:.1f} s without map, "
        f"{parts['int_ee_me'][5]:.1f} s with it (rasters {', '.join('x'.join(map(str, s)) for s in sizes)} px)"
    )
    batch = np.arange(min(args.batch, len(parts["int_ee"][1])))

    def step(name: str):
        hp, index, model, registrar, opt, _ = parts[name]
        ds = TrajectronDataset(index, augment=True, seed=0)
        registrar.model_dict.train()

        def call():
            model.step_annealers(index.node_type)
            opt.zero_grad()
            loss = model.train_loss(tt.collate([ds[int(i)] for i in batch]), index.node_type)
            loss.backward()
            torch.nn.utils.clip_grad_value_(registrar.parameters(), hp["grad_clip"])
            opt.step()

        return call

    def predict(name: str):
        _, index, model, registrar, _, _ = parts[name]

        def call():
            registrar.model_dict.eval()
            most_likely(model, index, batch_size=args.batch)

        return call

    lines = []
    print(f"\n{'what':<28} {'int_ee ms [p10-p90]':>24} {'int_ee_me ms [p10-p90]':>24} {'int_ee / int_ee_me':>22}")
    for what, make, unit in (
        (f"training iteration batch={len(batch)}", step, "iterations/min"),
        (f"predict all {len(parts['int_ee'][1])} items", predict, "calls/min"),
    ):
        before = load()
        t = interleave({k: make(k) for k in parts}, args.rounds)
        after = load()
        per_min = [60 / np.median(t[k]) for k in parts]
        rate = f"{per_min[0]:.1f} / {per_min[1]:.1f} {unit}"
        print(f"{what:<28} {ms(t['int_ee']):>24} {ms(t['int_ee_me']):>24} {rate:>22}")
        lines.append(ratio_line(what, "int_ee", "int_ee_me", t["int_ee_me"], t["int_ee"], before, after))
    print("\n".join(lines))
    tmp.cleanup()


if __name__ == "__main__":
    main()
