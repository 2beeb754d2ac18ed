"""The steps of `make results` (`python -m mtpp.report.readme --run`): each one's name (its folder under
outputs/results/), its command as a user types it, the steps and data it reads, and `run_steps`, which runs them and
reuses a finished step whose inputs did not change (its record: mtpp.report.records), so the results can be made in
parts; `plan` says what would run, `made_with` which code made them. mtpp.report.readme renders the README's blocks.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from mtpp.crossval import GROUPS
from mtpp.errors import ConfigError
from mtpp.fsutil import write_json_atomic
from mtpp.report import records
from mtpp.rundir import lock

ROOT = Path("outputs/results")
REAL = "../shared/data/nuscenes-mini-scenarionet"
REAL_DATA = ["data=scenarionet", f"data.dataroot={REAL}", "data.split.ratios=[0,0,1]"]
BASELINES = "baselines=[cv,ca,ctrv,kalman]"


BEST = re.compile(r"\{best(?::([\w-]+))?\}")  # {best} or {best:<step>}: that training step's best checkpoint


@dataclass(frozen=True)
class Step:
    name: str  # folder under ROOT
    argv: tuple[str, ...]  # the command, as a user types it ({best}: the main job's best checkpoint, {best:S} step S's)
    hydra: bool = True  # a Hydra app (its run folder is appended); plain CLIs name their outputs in argv
    reads: tuple[str, ...] = ()  # the steps whose folders it reads ({best}: main's checkpoint, {best:S}: S's)
    data: tuple[str, ...] = ()  # the ScenarioNet dataroots it reads (the synthetic world is made by the code)
    resumes: bool = False  # its tool finishes an interrupted run of the same inputs in its folder, keeping what it did

    def command(self) -> str:
        argv = [BEST.sub(lambda m: f"{ROOT}/{m.group(1) or 'main'}/checkpoints/<best>.ckpt", a) for a in self.argv]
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
PAPER_SIZE = (
    "model.d_model=128",
    "model.encoder_layers=6",
    "model.decoder_layers=6",
    "model.heads=8",
    "model.ff_dim=512",
)
BUDGET_RUNS = {  # step: its row label in compare-synthetic and Tables 3-4
    "budget-mtpp-paper": "MTPP paper-sized (budget)",
    "budget-mtpp-cpu": "MTPP CPU-sized (budget)",
    "budget-mtpp-cv": "MTPP CPU-sized prior=cv (budget)",
}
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
    # same training samples (experiment=quick's) and device: MTPP paper-sized (conf/model defaults), CPU-sized, with
    # model.prior=cv, and Trajectron++ with a map (int_ee_me, a raster of our map) beside trajectron-synthetic
    Step("budget-mtpp-paper", ("python", "train.py", "experiment=quick_budget", *PAPER_SIZE)),
    Step("budget-mtpp-cpu", ("python", "train.py", "experiment=quick_budget")),
    Step("budget-mtpp-cv", ("python", "train.py", "experiment=quick_budget", "model.prior=cv")),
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
            f"predictions={{MTPP: {ROOT}/eval-synthetic/predictions.npz, Trajectron++: {TPP_RUN}/predictions.npz, "
            + ", ".join(f"{label}: {ROOT}/eval-{b}/predictions.npz" for b, label in BUDGET_RUNS.items())
            + f", Trajectron++ (map): {ROOT}/trajectron-synthetic-map/predictions.npz}}",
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
    interrupted one resumes: mtpp.crossval keeps the finished folds (their stored config is checked)."""
    argv = ("python", "-m", "mtpp.crossval", "--dataroot", REAL, "--out", f"{ROOT}/{name}", "--methods", *methods)
    return Step(name, argv + (("--extra", *extra) if extra else ()), hydra=False, data=(REAL,), resumes=True)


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
    + (f"{ROOT}/trajectron-synthetic-map", "--labels", *BUDGET_RUNS.values(), "Trajectron++", "Trajectron++ (map)")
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


def record(name: str) -> dict | None:
    """The record of step `name` (`ROOT/<name>/.step.json`: written when it succeeded), or None."""
    return records.read(ROOT / name / records.RECORD)


def inputs(step: Step, code: str) -> dict:
    """What a step's results depend on: its command, the code (`code`: records.code_digest) and packages, the data
    it reads and the runs of the steps it reads (their records' run ids: an upstream run again is a new input)."""
    return {
        "argv": list(step.argv),
        "hydra": step.hydra,
        "code": code,
        "packages": records.packages(),
        "data": {root: records.data_digest(root) for root in step.data},
        "reads": {name: (record(name) or {}).get("run") for name in step.reads},
    }


def _changed(rec: dict, now: dict) -> str | None:
    """Why the finished record `rec` does not match the inputs `now` (None if it does)."""
    old = rec.get("inputs") or {}
    if (old.get("argv"), old.get("hydra")) != (now["argv"], now["hydra"]):
        return "its command changed"
    if old.get("code") != now["code"]:
        return f"the code changed (it was made at commit {(rec.get('code') or {}).get('commit', 'unknown')})"
    if old.get("packages") != now["packages"]:
        return f"the packages changed (it was made with {old.get('packages')})"
    for root, digest in now["data"].items():
        if (old.get("data") or {}).get(root) != digest:
            return f"the data in {root} changed"
    for name, run in now["reads"].items():
        if run is None:
            return f"its upstream step {name} has no record"
        if (old.get("reads") or {}).get(name) != run:
            return f"its upstream step {name} was made again since"
    if (old.get("data"), old.get("reads")) != (now["data"], now["reads"]):
        return "the data or steps it reads changed"
    return None


@dataclass(frozen=True)
class Decision:
    """What `run_steps` does with a step: reuse its finished folder, or run it (`resume`: in its folder as left)."""

    step: Step
    run: bool
    reason: str
    resume: bool = False


def decide(step: Step, code: str, rerun: set[str], fresh: bool = False) -> Decision:
    """Reuse `step` if its record matches its inputs; else run it afresh, or resume it where it was interrupted with
    the same inputs and its tool resumes (`step.resumes`). `rerun`: the steps run before it in this pass."""
    folder = ROOT / step.name
    if fresh:
        return Decision(step, True, "fresh: every step runs again")
    if up := next((name for name in step.reads if name in rerun), None):
        return Decision(step, True, f"its upstream step {up} runs before it")
    now = inputs(step, code)
    rec = records.read(folder / records.RECORD)
    if rec is not None:
        why = _changed(rec, now)
        if why is not None:
            return Decision(step, True, why)
        made = f"made {rec.get('ended')} at commit {(rec.get('code') or {}).get('commit', 'unknown')}"
        return Decision(step, False, f"{made}, with the same command, code, packages, data and upstream runs")
    if not folder.exists():
        return Decision(step, True, "not run yet")
    started = records.read(folder / records.STARTED)
    if step.resumes and started is not None and started.get("digest") == records.digest(now):
        return Decision(step, True, "interrupted; resumed with the same inputs (its tool keeps what it finished)", True)
    return Decision(step, True, "interrupted (its folder has no record)")


def _check_order(steps: tuple[Step, ...]) -> None:
    names = [st.name for st in steps]
    for i, st in enumerate(steps):
        for name in st.reads:
            if name in names[i + 1 :]:
                raise SystemExit(f"mtpp: error: step {st.name!r} reads step {name!r}, which comes after it")


def plan(steps: tuple[Step, ...], fresh: bool = False) -> list[Decision]:
    """What `run_steps(steps, fresh)` would do with each step, and why; runs and writes nothing."""
    _check_order(steps)
    code, rerun, out = records.code_digest(), set(), []
    for step in steps:
        out.append(decide(step, code, rerun, fresh))
        if out[-1].run:
            rerun.add(step.name)
    return out


def print_plan(steps: tuple[Step, ...], fresh: bool = False) -> None:
    """One line per step: `reuse NAME: why` or `run NAME: why`."""
    for d in plan(steps, fresh):
        print(f"{'run' if d.run else 'reuse'} {d.step.name}: {d.reason}", flush=True)


def run_steps(steps: tuple[Step, ...], fresh: bool = False) -> None:
    """Run `steps` in order into ROOT, reusing each one whose record matches its inputs (`decide`; fresh: none). A
    step that runs has its folder removed first (unless it resumes); its record is written when it succeeds, so a
    failed or interrupted step has none. A failure is one line naming the step."""
    _check_order(steps)
    ROOT.mkdir(parents=True, exist_ok=True)
    try:
        lock(ROOT)  # one `make results` at a time: another would remove this one's folders
    except ConfigError as e:
        raise SystemExit(f"mtpp: error: {e}") from None
    rerun: set[str] = set()
    for step in steps:
        code = records.code_digest()
        d = decide(step, code, rerun, fresh)
        print(f"{'run' if d.run else 'reuse'} {step.name}: {d.reason}", flush=True)
        if d.run:
            rerun.add(step.name)
            _run(d, code)


def _run(d: Decision, code: str) -> None:
    step, folder = d.step, ROOT / d.step.name
    if folder.exists() and not d.resume:
        print(f"removing {folder}", flush=True)
        shutil.rmtree(folder)
    now = inputs(step, code)
    started, t0 = datetime.now().astimezone().isoformat(timespec="seconds"), time.monotonic()
    write_json_atomic(folder / records.STARTED, {"digest": records.digest(now), "started": started})
    argv = [sys.executable if a == "python" else a for a in step.argv]
    argv = [BEST.sub(lambda m: str(best_checkpoint(ROOT / (m.group(1) or "main"))), a) for a in argv]
    if step.hydra:
        argv.append(f"hydra.run.dir={folder}")
    print("+", step.command(), flush=True)
    rc = subprocess.run(argv).returncode
    if rc != 0:
        raise SystemExit(
            f"mtpp: error: step {step.name!r} failed (exit code {rc}; no record, so it runs again): {step.command()}"
        )
    if records.code_digest() != code:
        raise SystemExit(
            f"mtpp: error: step {step.name!r}: the code changed while it ran (no record, so it runs again)"
        )
    commit, head = records.head_code()
    rec = {
        "step": step.name,
        "run": uuid.uuid4().hex,  # what the steps that read this one record as their input
        "digest": records.digest(now),
        "inputs": now,
        "command": argv,
        "code": {"commit": commit, "digest": code, "dirty": code != head},
        "started": started,
        "ended": datetime.now().astimezone().isoformat(timespec="seconds"),
        "seconds": round(time.monotonic() - t0, 1),
        "resumed": d.resume,  # seconds: this part only
    }
    write_json_atomic(folder / records.RECORD, rec)
    (folder / records.STARTED).unlink(missing_ok=True)


@dataclass(frozen=True)
class Made:
    """The code a set of finished steps was made with (for the README's stamps)."""

    commits: tuple[str, ...]  # the commits their records name, each once
    head: str  # HEAD's short commit
    current: bool  # every step has a record made with the code of HEAD's tree (CODE's content: docs do not count)
    dirty: bool  # some step was made with uncommitted code (its record's commit is not all of its code)
    missing: tuple[str, ...]  # the steps without a record

    @property
    def commit(self) -> str:
        """The commit to name: HEAD where every step was made with HEAD's code, else the records' commits."""
        return self.head if self.current else ", ".join(self.commits) or "unknown"


def made_with(steps: tuple[Step, ...]) -> Made:
    """The commits and code the records of `steps` name, against HEAD's."""
    head, head_digest = records.head_code()
    recs = {st.name: record(st.name) for st in steps}
    done = [r for r in recs.values() if r is not None]
    missing = tuple(name for name, r in recs.items() if r is None)
    digests = {(r.get("code") or {}).get("digest") for r in done}
    commits = tuple(sorted({(r.get("code") or {}).get("commit", "unknown") for r in done}))
    current = not missing and head_digest is not None and digests == {head_digest}
    return Made(commits, head, current, any((r.get("code") or {}).get("dirty") for r in done), missing)
