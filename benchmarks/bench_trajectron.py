"""Benchmark MTPP against Trajectron++ on the same samples: prediction latency per agent at batch 1 and 256 (network
forward of MTPP's cached AR rollout vs Trajectron++'s most-likely prediction, both from ready batches) and training
samples/s (one optimiser step each on the same 256 training samples). The two are interleaved call by call
(benchmarks/_timing.py), medians with the p10-p90 spread, one RATIO line per comparison (> 1: MTPP is faster).
Both models are built at the sizes they are trained with (MTPP: the `--mtpp-overrides` model, default
experiment=quick; Trajectron++: the official int_ee hyperparameters); weights are untrained, which does not
change the cost of a forward or a step.

    python benchmarks/bench_trajectron.py [--rounds 10] [--threads 1] [data overrides, default experiment=quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _timing import interleave, load, load_note, ms, ratio_line


def mtpp_parts(overrides: list[str], threads: int | None):
    """(DataModule, MTPPModule) of the composed train config; the module is built as train.py builds it."""
    import torch
    from hydra.utils import instantiate

    from mtpp.baselines.trajectron.shared_samples import compose_data

    if threads:
        torch.set_num_threads(threads)
    cfg = compose_data(overrides)
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("test")
    torch.manual_seed(0)
    module = instantiate(cfg.model)  # as train.py builds it
    return dm, module


def main() -> None:
    import torch

    from mtpp.baselines.trajectron import compat
    from mtpp.baselines.trajectron.config import hyperparams
    from mtpp.baselines.trajectron.dataset import SampleIndex, TrajectronDataset
    from mtpp.baselines.trajectron.fit import build_model, make_optimizer
    from mtpp.baselines.trajectron.shared_samples import load_samples
    from mtpp.data.batch import Batch

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=10, help="interleaved rounds per comparison")
    p.add_argument("--threads", type=int, default=1, help="torch threads for both")
    p.add_argument("--batch", type=int, default=256, help="the large batch (prediction) and the training batch")
    args, overrides = p.parse_known_args()
    overrides = overrides or ["experiment=quick"]
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    dm, module = mtpp_parts(overrides, args.threads)
    samples = load_samples(overrides)
    tt = compat.load()
    hp = hyperparams(batch_size=args.batch)
    test = SampleIndex(tt, samples, samples.splits["test"], hp)
    train = SampleIndex(tt, samples, samples.splits["train"], hp)
    model, registrar = build_model(tt, train.env, hp, "cpu")
    opt_t, _ = make_optimizer(registrar, hp)
    opt_m = torch.optim.Adam(module.parameters(), lr=5e-4)
    print(
        f"set up in {time.perf_counter() - t0:.0f} s: {len(samples.splits['train'])} train / "
        f"{len(samples.splits['test'])} test samples of `{' '.join(overrides)}`; torch threads "
        f"{torch.get_num_threads()}; {load_note()}"
    )

    def mtpp_batch(split: str, n: int):
        ds = dm.dataset(split)
        return Batch.collate([ds[i] for i in range(min(n, len(ds)))])

    def tpp_batch(index, n: int):
        ds = TrajectronDataset(index)
        return tt.collate([ds[i] for i in range(min(n, len(ds)))])

    node = model.node_models_dict[test.node_type]

    def tpp_predict(b):
        fhi, x, _y, x_st, _y_st, nb, nb_edge, robot, _m = b

        def call():
            with torch.no_grad():
                return node.predict(
                    inputs=x,
                    inputs_st=x_st,
                    first_history_indices=fhi,
                    neighbors=nb,
                    neighbors_edge_value=nb_edge,
                    robot=robot,
                    map=None,
                    prediction_horizon=hp["prediction_horizon"],
                    num_samples=1,
                    z_mode=True,
                    gmm_mode=True,
                    full_dist=False,
                )

        return call

    def mtpp_predict(b):
        def call():
            with torch.no_grad():
                return module(b).paths

        return call

    lines = []
    print(f"\n{'what':<22} {'MTPP ms [p10-p90]':>22} {'Trajectron++ ms [p10-p90]':>26} {'per agent MTPP / T++ ms':>24}")
    module.eval()
    registrar.model_dict.eval()
    for n in (1, args.batch):
        fns = {"MTPP": mtpp_predict(mtpp_batch("test", n)), "Trajectron++": tpp_predict(tpp_batch(test, n))}
        rounds = args.rounds * (10 if n == 1 else 1)
        before = load()
        t = interleave(fns, rounds)
        after = load()
        per = [np.median(t[k]) * 1e3 / n for k in fns]
        print(
            f"{f'predict batch={n}':<22} {ms(t['MTPP']):>22} {ms(t['Trajectron++']):>26} "
            f"{f'{per[0]:.2f} / {per[1]:.2f}':>24}"
        )
        lines.append(
            ratio_line(
                f"predict batch={n} latency", "MTPP", "Trajectron++", t["Trajectron++"], t["MTPP"], before, after
            )
        )
    module.train()
    registrar.model_dict.train()
    bm, bt = mtpp_batch("train", args.batch), tpp_batch(train, args.batch)
    future = bm.future

    def mtpp_step():
        loss, *_ = module.loss(module(bm, future=future if module.net_cfg.decoding == "nar" else None), bm)
        opt_m.zero_grad()
        loss.backward()
        opt_m.step()

    def tpp_step():
        model.step_annealers(train.node_type)
        opt_t.zero_grad()
        loss = model.train_loss(bt, train.node_type)
        loss.backward()
        torch.nn.utils.clip_grad_value_(registrar.parameters(), hp["grad_clip"])
        opt_t.step()

    before = load()
    t = interleave({"MTPP": mtpp_step, "Trajectron++": tpp_step}, args.rounds)
    after = load()
    sps = [args.batch / np.median(t[k]) for k in ("MTPP", "Trajectron++")]
    print(
        f"{f'train step batch={args.batch}':<22} {ms(t['MTPP']):>22} {ms(t['Trajectron++']):>26} "
        f"{f'{sps[0]:.0f} / {sps[1]:.0f} samples/s':>24}"
    )
    lines.append(
        ratio_line(
            f"training batch={args.batch} samples/s",
            "MTPP",
            "Trajectron++",
            t["Trajectron++"],
            t["MTPP"],
            before,
            after,
        )
    )
    print("\n".join(lines))


if __name__ == "__main__":
    main()
