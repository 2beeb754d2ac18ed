"""The steps of `make results` (`python -m mtpp.report.readme --run`): each one's name (its folder under
outputs/results/), its command as a user types it, and `run_steps`, which runs them; mtpp.report.readme renders the
README's blocks from what they wrote.
"""

from __future__ import annotations

import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from mtpp.crossval import GROUPS

ROOT = Path("outputs/results")
REAL = "../shared/data/nuscenes-mini-scenarionet"
REAL_DATA = ["data=scenarionet", f"data.dataroot={REAL}", "data.split.ratios=[0,0,1]"]
BASELINES = "baselines=[cv,ca,ctrv,kalman]"


@dataclass(frozen=True)
class Step:
    name: str  # folder under ROOT
    argv: tuple[str, ...]  # the command, as a user types it (with {best} for the main job's best checkpoint)
    hydra: bool = True  # a Hydra app (its run folder is appended); plain CLIs name their outputs in argv

    def command(self) -> str:
        argv = [a.replace("{best}", f"{ROOT}/main/checkpoints/<best>.ckpt") for a in self.argv]
        cmd = " ".join(shlex.quote(a) if any(c in a for c in " {}[]") else a for a in argv)
        return cmd + (f" hydra.run.dir={ROOT / self.name}" if self.hydra else "")


# Trajectron++ (mtpp.baselines.trajectron): trained on the main job's training samples (experiment=quick) to a
# validation plateau, one thread, batch 128 (measured: samples/s hardly depends on the batch, so smaller batches give
# more updates per minute), at most 90 min (the CPU budget: the plateau or the cap, whichever comes first; the
# budget is printed beside the rows); on the real scenes, with that model and leave-one-scene-out (<= 3 min per fold).
TPP = "python", "-m", "mtpp.baselines.trajectron"
TPP_RUN = f"{ROOT}/trajectron-synthetic"
TPP_TRAIN = ("--threads", "1", "--batch-size", "128", "--max-minutes", "90")
TPP_LOSO = (
    "--threads",
    "1",
    "--batch-size",
    "32",
    "--val-every",
    "25",
    "--min-iters",
    "400",
    "--patience",
    "4",
    "--max-minutes",
    "3",
)
STEPS = (
    Step(
        "realism",
        ("python", "-m", "mtpp.report.realism", "default", f"real={REAL}", "--json", f"{ROOT}/realism/realism.json"),
        hydra=False,
    ),
    Step("main", ("python", "train.py", "experiment=quick")),
    Step("eval-synthetic", ("python", "eval.py", "ckpt_path={best}", "data.max_eval_samples=3000")),
    Step("trajectron-synthetic", (*TPP, "train", "--run-dir", TPP_RUN, *TPP_TRAIN, "experiment=quick"), hydra=False),
    Step(
        "compare-synthetic",
        (
            "python",
            "-m",
            "mtpp.compare",
            "data.max_eval_samples=3000",
            f"predictions={{MTPP: {ROOT}/eval-synthetic/predictions.npz, Trajectron++: {TPP_RUN}/predictions.npz}}",
            BASELINES,
        ),
    ),
    Step("eval-real", ("python", "eval.py", "ckpt_path={best}", *REAL_DATA)),
    Step(
        "trajectron-real",
        (*TPP, "predict", "--run-dir", TPP_RUN, "--out", f"{ROOT}/trajectron-real/predictions.npz", *REAL_DATA),
        hydra=False,
    ),
    Step(
        "trajectron-real-loso",
        (*TPP, "crossval", "--run-dir", f"{ROOT}/trajectron-real-loso", *TPP_LOSO, *REAL_DATA),
        hydra=False,
    ),
    Step(
        "compare-real",
        (
            "python",
            "-m",
            "mtpp.compare",
            *REAL_DATA,
            f"predictions={{MTPP-synthetic: {ROOT}/eval-real/predictions.npz, "
            f"Trajectron++-synthetic: {ROOT}/trajectron-real/predictions.npz, "
            f"Trajectron++-real-LOSO: {ROOT}/trajectron-real-loso/predictions.npz}}",
            BASELINES,
        ),
    ),
)


def crossval_step(name: str, methods: tuple[str, ...], *extra: str) -> Step:
    """`python -m mtpp.crossval` over the real scenes into ROOT/name (`extra`: train.py overrides of every fold)."""
    argv = ("python", "-m", "mtpp.crossval", "--dataroot", REAL, "--out", f"{ROOT}/{name}", "--methods", *methods)
    return Step(name, argv + (("--extra", *extra) if extra else ()), hydra=False)


# Real traffic: leave-one-scene-out over the real scenes, the recipe, its variants and the paper's defaults (the
# method groups are conf/crossval.yaml's)
CROSSVAL = crossval_step("crossval", GROUPS["crossval"], "seed=0")  # the seed table's seed 0 (train.py's is 42)
# The recipe's ablations (seed 0), a step and a block of their own: 5 more pre-trainings, ~1.5 h on 2 cores
CROSSVAL_ABLATIONS = crossval_step("crossval-ablations", GROUPS["ablations"], "seed=0")
# The same cross-validation with other training seeds (the pre-training and the fine-tuning)
CROSSVAL_SEEDS = tuple(crossval_step(f"crossval-seed{seed}", GROUPS["seeds"], f"seed={seed}") for seed in (1, 2, 3, 4))
STEPS = STEPS + (CROSSVAL, *CROSSVAL_SEEDS, CROSSVAL_ABLATIONS)
# Tables 1, 2, 5 from the reduced runs; Tables 3-4 from the synthetic comparison (MTPP main job vs Trajectron++)
TABLES = Step(
    "tables",
    (
        "python",
        "-m",
        "mtpp.report",
        f"{ROOT}/tables",
        f"{ROOT}/compare-synthetic",
        "--run-missing",
        "--experiment",
        "tables",
        "--sweeps",
        "decoding",
        "ablation",
        "--out",
        f"{ROOT}/tables",
    ),
    hydra=False,
)
TPP_STEPS = {
    "synthetic": ("trajectron-synthetic",),
    "real": ("trajectron-synthetic", "trajectron-real", "trajectron-real-loso"),
}
# the blocks `--only` rewrites alone, and the steps that make their runs
BLOCK_STEPS = {
    "realism": ("realism",),
    "crossval": (CROSSVAL.name,),
    "crossval-ablations": (CROSSVAL.name, CROSSVAL_ABLATIONS.name),
    "crossval-speed": (CROSSVAL.name,),
    "crossval-seeds": (CROSSVAL.name, *(st.name for st in CROSSVAL_SEEDS)),
}


def best_checkpoint(run: Path) -> Path:
    found = sorted((run / "checkpoints").glob("epoch*.ckpt"))
    if not found:
        raise SystemExit(f"mtpp: error: no best checkpoint under {run / 'checkpoints'}: run the main job first")
    return found[-1]


def run_steps(steps: tuple[Step, ...]) -> None:
    for step in steps:
        argv = [sys.executable if a == "python" else a for a in step.argv]
        if any("{best}" in a for a in argv):
            argv = [a.replace("{best}", str(best_checkpoint(ROOT / "main"))) for a in argv]
        if step.hydra:
            argv.append(f"hydra.run.dir={ROOT / step.name}")
        print("+", step.command(), flush=True)
        if subprocess.run(argv).returncode != 0:
            raise SystemExit(f"mtpp: error: step {step.name!r} failed: {step.command()}")
