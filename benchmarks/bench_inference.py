"""Benchmark online inference: latency of `Predictor.predict` (lane processing + network + world transform) for
1 and 32 agents of a synthetic scene, with the eager naive rollout, the eager key/value-cached rollout and the
torch.export program (`Predictor.export`). Paper sizes; the three interleaved call by call in one fresh process
(benchmarks/_timing.py): medians with the p10-p90 spread, and one RATIO line per method and agent count.

    python benchmarks/bench_inference.py [--map lane] [--agents 1 32] [--repeats 20] [--threads N]
"""

from __future__ import annotations

import argparse
import pickle
import resource
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from _timing import load, load_note, ratio_line, spread

H = 4  # history steps besides the current one (conf/data/_process.yaml)


def scene_inputs(tmp: Path, want: int) -> dict:
    """Centrelines, successors, drivable area and >= `want` histories that pass lane processing."""
    from mtpp.data.lane_index import LaneIndex
    from mtpp.data.samples import ProcessConfig, sample_inputs
    from mtpp.data.smoothing import input_positions
    from mtpp.sources.nusc import NuScenesSource
    from mtpp.world import generate_world

    generate_world(tmp / "world", scenes=1, seed=0)
    scene = next(iter(NuScenesSource(tmp / "world").scenes()))
    cfg, index = ProcessConfig(), LaneIndex(scene.lanes.centerlines, scene.lanes.successors)
    hist = {}
    for t in range(H, scene.num_steps):
        for inst, tr in scene.tracks.items():
            xy = tr.xy[t - H : t + 1]
            if tr.is_vehicle and tr.valid[t - H : t + 1].all() and np.isfinite(xy).all():
                past = input_positions(xy, np.ones(len(xy), bool), scene.dt, cfg.smoothing)  # as Predictor does
                s, _ = sample_inputs(past, np.full(len(xy), np.nan), index, cfg, scene.dt)
                if s is not None and len(hist) < want:
                    hist[f"{inst}@{t}"] = xy
    return {
        "centerlines": scene.lanes.centerlines,
        "successors": scene.lanes.successors,
        "drivable": scene.drivable,
        "histories": hist,
    }


METHODS = ("naive", "cached", "exported")


def _time(ckpt: str, inputs_file: str, agents: list[int], repeats: int, threads: int | None) -> dict:
    """All three methods in one process, calls interleaved round-robin, the order reversed every other round
    (so load changes hit all alike); seconds per call, and the load average before and after."""
    import torch

    from mtpp.predictor import Predictor

    if threads:
        torch.set_num_threads(threads)
    x = pickle.loads(Path(inputs_file).read_bytes())
    predictors = {m: Predictor.from_checkpoint(ckpt, incremental=m != "naive") for m in METHODS}
    predictors["exported"].load_exported(Path(ckpt).with_suffix(".pt2"))
    for p in predictors.values():
        p.set_map(x["centerlines"], x["successors"], x["drivable"])
    ids = list(x["histories"])
    out = {m: {} for m in METHODS}
    for n in agents:
        hist = {k: x["histories"][k] for k in ids[:n]}
        times = {m: [] for m in METHODS}
        for m, p in predictors.items():
            first = p.predict(hist)  # warm-up (and the lane extension memo, as in a running system)
            out[m][n] = {
                "paths": np.stack([first[k].paths for k in hist if not first[k].dropped]),
                "kept": sum(not q.dropped for q in first.values()),
            }
        before = load()
        for r in range(repeats if n <= 8 else max(3, repeats // 4)):
            for m in METHODS if r % 2 == 0 else reversed(METHODS):
                t0 = time.perf_counter()
                predictors[m].predict(hist)
                times[m].append(time.perf_counter() - t0)
        for m in METHODS:
            out[m][n]["s"], out[m][n]["load"] = times[m], (before, load())
    out["peak"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["threads"] = torch.get_num_threads()
    return out


def in_subprocess(fn, *args):
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", default="lane", choices=["none", "map", "lane"])
    parser.add_argument("--agents", type=int, nargs="+", default=[1, 32])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's, one per core)")
    args = parser.parse_args()
    import lightning as L
    import torch

    from mtpp.models import MTPPModule
    from mtpp.predictor import Predictor

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        inputs = scene_inputs(tmp, max(args.agents))
        if len(inputs["histories"]) < max(args.agents):
            raise SystemExit(f"only {len(inputs['histories'])} agents pass lane processing")
        (tmp / "inputs.pkl").write_bytes(pickle.dumps(inputs))
        torch.manual_seed(0)
        # paper sizes, untrained (latency does not depend on weights)
        module = MTPPModule(map_encoder=args.map, decoding="ar")
        trainer = L.Trainer(
            accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp
        )
        trainer.strategy.connect(module)
        ckpt = tmp / "model.ckpt"
        trainer.save_checkpoint(ckpt)
        t0 = time.perf_counter()
        Predictor.from_checkpoint(ckpt).export(ckpt.with_suffix(".pt2"))
        export_s = time.perf_counter() - t0
        res = in_subprocess(_time, str(ckpt), str(tmp / "inputs.pkl"), args.agents, args.repeats, args.threads)
    print(
        f"model {args.map}/ar, paper sizes, torch threads {res['threads']}; {load_note()}; "
        f"Predictor.export took {export_s:.0f} s; peak RSS of the process with all three {res['peak']:.0f} MiB"
    )
    print(
        f"{'method':<10} {'agents':>6} {'ms/call [p10-p90]':>20} {'agents/s':>9} {'ratio vs naive':>15} "
        f"{'max|diff| m':>12}"
    )
    lines = []
    for n in args.agents:
        base = res["naive"][n]["s"]
        for m in METHODS:
            r = res[m][n]
            med, lo, hi = spread(r["s"])
            diff = np.abs(r["paths"] - res["cached"][n]["paths"]).max()
            ratio = spread([b / t for b, t in zip(base, r["s"])])[0]
            print(
                f"{m:<10} {r['kept']:>6} {f'{med * 1e3:.1f} [{lo * 1e3:.1f}-{hi * 1e3:.1f}]':>20} "
                f"{n / med:>9.0f} {ratio:>15.2f} {diff:>12.1e}"
            )
            if m != "naive":
                lines.append(ratio_line(f"inference agents={n}", m, "naive", base, r["s"], *r["load"]))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
