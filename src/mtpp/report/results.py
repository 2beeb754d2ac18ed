"""The steps of `make results`: each one's name (its folder under outputs/results/), its command as a user types it,
the steps and data it reads and the threads it runs on (mtpp.report.pipeline runs them, reusing the finished ones);
mtpp.report.readme renders the README's blocks from their folders."""

from __future__ import annotations

from mtpp.crossval import GROUPS
from mtpp.report.pipeline import ROOT, Step

REAL = "../shared/data/nuscenes-mini-scenarionet"
REAL_DATA = ["data=scenarionet", f"data.dataroot={REAL}", "data.split.ratios=[0,0,1]"]
BASELINES = "baselines=[cv,ca,ctrv,kalman,lane_cv]"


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
PAPER_SIZE = (
    "model.d_model=128",
    "model.encoder_layers=6",
    "model.decoder_layers=6",
    "model.heads=8",
    "model.ff_dim=512",
)
BUDGET_RUNS = {  # step: its row label in compare-synthetic and Tables 3-4 (a key of a Hydra dict: no ( ) [ ] , =)
    "budget-mtpp-paper": "MTPP paper-sized",
    "budget-mtpp-cpu": "MTPP CPU-sized",
    "budget-mtpp-cv": "MTPP CPU-sized CV prior",
}
TPP_LABEL, TPP_MAP_LABEL = "Trajectron++", "Trajectron++ with a map"  # trajectron-synthetic(-map)'s row labels
STEPS = (
    Step(
        "realism",
        ("python", "-m", "mtpp.report.realism", "default", f"real={REAL}", "--json", f"{ROOT}/realism/realism.json"),
        hydra=False,
        data=(REAL,),
    ),
    Step("main", ("python", "train.py", "experiment=quick")),
    Step("eval-synthetic", ("python", "eval.py", "ckpt_path={best}", "data.max_eval_samples=3000"), reads=("main",)),
    Step("trajectron-synthetic", (*TPP, "train", "--run-dir", TPP_RUN, *TPP_TRAIN, "experiment=quick"), hydra=False),
    # Tables 3-4 at equal budget: every learned row under one stopping rule (a plateau, or 90 min of training) on the
    # same training samples (experiment=quick's) and device, one thread each (as Trajectron++'s --threads 1), so two
    # of them can run side by side on 2 cores (`--steps`: lanes): MTPP paper-sized (conf/model defaults), CPU-sized,
    # with model.prior=cv, and Trajectron++ with a map (int_ee_me, a raster of our map) beside trajectron-synthetic
    Step("budget-mtpp-paper", ("python", "train.py", "experiment=quick_budget", *PAPER_SIZE), threads=1),
    Step("budget-mtpp-cpu", ("python", "train.py", "experiment=quick_budget"), threads=1),
    Step("budget-mtpp-cv", ("python", "train.py", "experiment=quick_budget", "model.prior=cv"), threads=1),
    *(
        Step(f"eval-{b}", ("python", "eval.py", f"ckpt_path={{best:{b}}}", "data.max_eval_samples=3000"), reads=(b,))
        for b in BUDGET_RUNS
    ),
    Step(
        "trajectron-synthetic-map",
        (*TPP, "train", "--run-dir", f"{ROOT}/trajectron-synthetic-map", "--map", *TPP_TRAIN, "experiment=quick"),
        hydra=False,
    ),
    Step(
        "compare-synthetic",
        (
            "python",
            "-m",
            "mtpp.compare",
            "data.max_eval_samples=3000",
            f"predictions={{MTPP: {ROOT}/eval-synthetic/predictions.npz, {TPP_LABEL}: {TPP_RUN}/predictions.npz, "
            + ", ".join(f"{label}: {ROOT}/eval-{b}/predictions.npz" for b, label in BUDGET_RUNS.items())
            + f", {TPP_MAP_LABEL}: {ROOT}/trajectron-synthetic-map/predictions.npz}}",
            BASELINES,
        ),
        reads=(
            "eval-synthetic",
            "trajectron-synthetic",
            *(f"eval-{b}" for b in BUDGET_RUNS),
            "trajectron-synthetic-map",
        ),
    ),
    Step("eval-real", ("python", "eval.py", "ckpt_path={best}", *REAL_DATA), reads=("main",), data=(REAL,)),
    Step(
        "trajectron-real",
        (*TPP, "predict", "--run-dir", TPP_RUN, "--out", f"{ROOT}/trajectron-real/predictions.npz", *REAL_DATA),
        hydra=False,
        reads=("trajectron-synthetic",),
        data=(REAL,),
    ),
    Step(
        "trajectron-real-loso",
        (*TPP, "crossval", "--run-dir", f"{ROOT}/trajectron-real-loso", *TPP_LOSO, *REAL_DATA),
        hydra=False,
        data=(REAL,),
    ),
)


def crossval_step(name: str, methods: tuple[str, ...], *extra: str) -> Step:
    """`python -m mtpp.crossval` over the real scenes into ROOT/name (`extra`: train.py overrides of every fold); an
    interrupted one resumes: mtpp.crossval keeps the finished folds (their stored config is checked). One thread, so
    two cross-validations run side by side on 2 cores (`--steps`: lanes); a fit's last digits depend a little on the
    thread count, which is why it is part of the step's inputs."""
    argv = ("python", "-m", "mtpp.crossval", "--dataroot", REAL, "--out", f"{ROOT}/{name}", "--methods", *methods)
    return Step(name, argv + (("--extra", *extra) if extra else ()), hydra=False, data=(REAL,), resumes=True, threads=1)


# Real traffic: leave-one-scene-out over the real scenes, the recipe, its variants and the paper's defaults (the
# method groups are conf/crossval.yaml's)
CROSSVAL = crossval_step("crossval", GROUPS["crossval"], "seed=0")  # the seed table's seed 0 (train.py's is 42)
# The recipe's ablations (seed 0), a step and a block of their own: 6 more pre-trainings, ~1.8 h on 2 cores
CROSSVAL_ABLATIONS = crossval_step("crossval-ablations", GROUPS["ablations"], "seed=0")
# The same cross-validation with other training seeds (the pre-training and the fine-tuning)
CROSSVAL_SEEDS = tuple(crossval_step(f"crossval-seed{seed}", GROUPS["seeds"], f"seed={seed}") for seed in (1, 2, 3, 4))
# The real folds of Trajectron++ for both methods (one fold definition: mtpp.data.split.leave_one_scene_out, with
# --val fewest its held-out validation scene): the recipe's folds as one predictions file (mtpp.ensemble of one
# seed), and Trajectron++ pre-trained on the world (trajectron-synthetic), then fine-tuned on each fold's scenes
CROSSVAL_TPP_FOLDS = Step(
    "crossval-tpp-folds",
    ("python", "-m", "mtpp.crossval", "--dataroot", REAL, "--out", f"{ROOT}/crossval-tpp-folds", "--methods")
    + ("recipe", "--val", "fewest", "--extra", "seed=0"),
    hydra=False,
    data=(REAL,),
    resumes=True,
    threads=1,
)
LOSO_PREDICTIONS = Step(
    "loso-predictions",
    ("python", "-m", "mtpp.ensemble", "--runs", f"{ROOT}/crossval-tpp-folds", "--method", "recipe")
    + ("--predictions", f"{ROOT}/loso-predictions/recipe.npz"),
    hydra=False,
    reads=("crossval-tpp-folds",),  # its data is the folds' (their stored configs)
)
TPP_FINETUNE = Step(
    "trajectron-real-finetune",
    (*TPP, "crossval", "--run-dir", f"{ROOT}/trajectron-real-finetune", *TPP_LOSO, *REAL_DATA)
    + ("--init-from", f"{TPP_RUN}/checkpoints/best.pt"),
    hydra=False,
    reads=("trajectron-synthetic",),
    data=(REAL,),
)
COMPARE_REAL = Step(
    "compare-real",
    (
        "python",
        "-m",
        "mtpp.compare",
        *REAL_DATA,
        f"predictions={{MTPP-synthetic: {ROOT}/eval-real/predictions.npz, "
        f"Trajectron++-synthetic: {ROOT}/trajectron-real/predictions.npz, "
        f"Trajectron++-real-LOSO: {ROOT}/trajectron-real-loso/predictions.npz, "
        f"Trajectron++-synthetic-then-real-LOSO: {ROOT}/trajectron-real-finetune/predictions.npz, "
        f"MTPP-recipe-LOSO: {ROOT}/loso-predictions/recipe.npz}}",
        BASELINES,
    ),
    reads=("eval-real", "trajectron-real", "trajectron-real-loso", "trajectron-real-finetune", "loso-predictions"),
    data=(REAL,),
)

# The learning-curve figure of the equal-budget rows (val FDE@6s against training minutes), into the docs
CURVES = Step(
    "curves",
    ("python", "-m", "mtpp.report.curves", *(f"{ROOT}/{b}" for b in BUDGET_RUNS), TPP_RUN)
    + (f"{ROOT}/trajectron-synthetic-map", "--labels", *BUDGET_RUNS.values(), TPP_LABEL, TPP_MAP_LABEL)
    + ("--out", "docs/img/learning-curves.png"),
    hydra=False,
    reads=(*BUDGET_RUNS, "trajectron-synthetic", "trajectron-synthetic-map"),
)
STEPS = STEPS + (CURVES, CROSSVAL_TPP_FOLDS, LOSO_PREDICTIONS, TPP_FINETUNE, COMPARE_REAL)
STEPS = STEPS + (CROSSVAL, *CROSSVAL_SEEDS, CROSSVAL_ABLATIONS)
# The training runs of Tables 1, 2, 5 and of the alpha and augmentation sweeps (experiment=tables), seeds 0 and 1;
# they read no other step, so they can run (and resume) before the comparisons exist
SWEEPS = Step(
    "sweeps",
    ("python", "-m", "mtpp.report", f"{ROOT}/sweeps", "--run-missing", "--experiment", "tables", "--sweeps")
    + ("decoding", "ablation", "alpha", "augmentation", "--seeds", "0", "1", "--out", f"{ROOT}/sweeps"),
    hydra=False,
    resumes=True,  # --run-missing trains only the jobs that have no finished run (metrics.json) yet
    threads=1,
    # its runs depend on the jobs these list and find (the tables it prints are the tables step's to make)
    report=("src/mtpp/report/build.py", "src/mtpp/report/runs.py"),
)
# The tables from those runs; Tables 3-4 from the synthetic comparison (MTPP main job vs Trajectron++)
TABLES = Step(
    "tables",
    ("python", "-m", "mtpp.report", f"{ROOT}/sweeps", f"{ROOT}/compare-synthetic", "--out", f"{ROOT}/tables"),
    hydra=False,
    reads=("sweeps", "compare-synthetic"),
)
TPP_STEPS = {
    "synthetic": (
        "trajectron-synthetic",
        *BUDGET_RUNS,
        *(f"eval-{b}" for b in BUDGET_RUNS),
        "trajectron-synthetic-map",
    ),
    "real": (
        "trajectron-synthetic",
        "trajectron-real",
        "trajectron-real-loso",
        "trajectron-real-finetune",
        "crossval-tpp-folds",
        "loso-predictions",
    ),
}
# the blocks `--only` rewrites alone, and the steps that make their runs
BLOCK_STEPS = {
    "main": ("main", "eval-real"),
    "processing": ("main", "eval-real"),
    "realism": ("realism",),
    **{f"compare-{k}": ("main", f"eval-{k}", *TPP_STEPS[k], f"compare-{k}") for k in TPP_STEPS},
    "crossval": (CROSSVAL.name,),
    "crossval-ablations": (CROSSVAL.name, CROSSVAL_ABLATIONS.name),
    "crossval-speed": (CROSSVAL.name,),
    "crossval-seeds": (CROSSVAL.name, *(st.name for st in CROSSVAL_SEEDS)),
}
