"""Benchmark online inference: latency of `Predictor.predict` (lane processing + network + world transform) for
1 and 32 agents of a synthetic scene, with the eager naive rollout, the eager key/value-cached rollout and the
torch.export program (`Predictor.export`). Paper sizes; the three interleaved in one fresh process.

    python benchmarks/bench_inference.py [--map lane] [--agents 1 32] [--repeats 20]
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

H = 4  # history steps besides the current one (conf/data/_process.yaml)


def scene_inputs(tmp: Path, want: int) -> dict:
    """Centrelines, successors, drivable area and >= `want` histories that pass lane processing."""
    from mtpp.data.lane_index import LaneIndex
    from mtpp.data.samples import ProcessConfig, sample_inputs
    from mtpp.data.smoothing import input_positions
    from mtpp.sources.nusc import NuScenesSource
    from mtpp.sources.world import generate_world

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
    return {"centerlines": scene.lanes.centerlines, "successors": scene.lanes.successors,
            "drivable": scene.drivable, "histories": hist}


METHODS = ("naive", "cached", "exported")


def _time(ckpt: str, inputs_file: str, agents: list[int], repeats: int) -> dict:
    """All three methods in one process, calls interleaved round-robin (so load changes hit all alike);
    median ms per call."""
    import torch

    from mtpp.predictor import Predictor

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
            out[m][n] = {"paths": np.stack([first[k].paths for k in hist if not first[k].dropped]),
                         "kept": sum(not q.dropped for q in first.values())}
        for _ in range(repeats if n <= 8 else max(3, repeats // 4)):
            for m, p in predictors.items():
                t0 = time.perf_counter()
                p.predict(hist)
                times[m].append(time.perf_counter() - t0)
        for m in METHODS:
            out[m][n]["ms"] = float(np.median(times[m])) * 1e3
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
        module = MTPPModule(args.map, "ar")  # paper sizes, untrained (latency does not depend on weights)
        trainer = L.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False,
                            default_root_dir=tmp)
        trainer.strategy.connect(module)
        ckpt = tmp / "model.ckpt"
        trainer.save_checkpoint(ckpt)
        t0 = time.perf_counter()
        Predictor.from_checkpoint(ckpt).export(ckpt.with_suffix(".pt2"))
        export_s = time.perf_counter() - t0
        res = in_subprocess(_time, str(ckpt), str(tmp / "inputs.pkl"), args.agents, args.repeats)
    print(f"model {args.map}/ar, paper sizes, torch threads {res['threads']}; "
          f"Predictor.export took {export_s:.0f} s; peak RSS of the process with all three {res['peak']:.0f} MiB")
    print(f"{'method':<10} {'agents':>6} {'ms/call':>8} {'agents/s':>9} {'ratio vs naive':>15} {'max|diff| m':>12}")
    for n in args.agents:
        for m in METHODS:
            r = res[m]
            diff = np.abs(r[n]["paths"] - res["cached"][n]["paths"]).max()
            print(f"{m:<10} {r[n]['kept']:>6} {r[n]['ms']:>8.1f} {n / r[n]['ms'] * 1e3:>9.0f} "
                  f"{res['naive'][n]['ms'] / r[n]['ms']:>15.2f} {diff:>12.1e}")


if __name__ == "__main__":
    main()
