"""`python -m mtpp.report [ROOTS...]` (`mtpp-tables`): scan run folders, write tables.md and tables.csv.

python -m mtpp.report                                  # outputs/ and multirun/ -> reports/tables.{md,csv}
python -m mtpp.report --run-missing --experiment quick # train what Tables 1, 2 and 5 lack, then rebuild
python -m mtpp.report --run-missing --sweeps all --extra data=nuscenes data.dataroot=/data/nuscenes
python -m mtpp.report --run-missing --experiment tables --sweeps alpha augmentation --seeds 0 1   # 2 seeds each
python -m mtpp.report --run-missing --sweeps alpha --seeds 0 1 --extra model.alpha=0.1,0.5 --dry-run  # 2 alphas
python -m mtpp.report --score-trajectron tpp.npz mtpp.npz --extra debug=tiny   # Tables 3-4 on matched samples
"""

from __future__ import annotations

import argparse
import itertools
import logging
import subprocess
import sys
import time
from pathlib import Path

from omegaconf import OmegaConf

from mtpp.cli import CONF_DIR
from mtpp.report.runs import default_variant, freeze, key_of, scan_comparisons, scan_runs
from mtpp.report.tables import build_tables, render_csv, render_markdown

log = logging.getLogger("mtpp.report")

SWEEP_DIR = Path(CONF_DIR) / "sweep"
MAIN_SWEEPS = ("decoding", "ablation")  # Tables 1, 2 and 5


def write_report(roots: list[Path], out_dir: Path) -> tuple[Path, Path]:
    """Scan `roots`, build every table and write out_dir/tables.md and tables.csv."""
    tables = build_tables(scan_runs(roots), scan_comparisons(roots), default_variant())
    out_dir.mkdir(parents=True, exist_ok=True)
    md, csv = out_dir / "tables.md", out_dir / "tables.csv"
    for path, text in ((md, render_markdown(tables)), (csv, render_csv(tables))):
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return md, csv


def override_key(override: str) -> str:
    """`model.alpha` of `model.alpha=0.1,0.5` (and of `+model.alpha=...`)."""
    return override.split("=", 1)[0].lstrip("+~")


def sweep_jobs(names: list[str], extra: list[str] = ()) -> dict[str, list[str]]:
    """{job name: overrides} of the named conf/sweep files, their sweeper params expanded (comma lists). An
    override in `extra` that names a swept key replaces that axis, as on a `train.py -m` command line
    (`model.alpha=0.1,0.5`: two alphas)."""
    replaced = {override_key(o): o.split("=", 1)[1] for o in extra if "=" in o}
    available = sorted(p.stem for p in SWEEP_DIR.glob("*.yaml") if not p.stem.startswith("_"))
    if names == ["all"]:
        names = available
    jobs: dict[str, list[str]] = {}
    for name in names:
        if name not in available:
            raise SystemExit(f"mtpp-tables: error: unknown sweep {name!r}; choose from {available} or 'all'")
        params = OmegaConf.select(OmegaConf.load(SWEEP_DIR / f"{name}.yaml"), "hydra.sweeper.params") or {}
        grid = [[f"{k}={v.strip()}" for v in str(replaced.get(k, vals)).split(",")] for k, vals in params.items()]
        for combo in itertools.product(*grid):
            jobs.setdefault(",".join(sorted(combo)), list(combo))
    return jobs


def planned_key(overrides: list[str]) -> tuple:
    """The (setting, variant) key a train.py run with these overrides would get."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=overrides, return_hydra_config=True)
    choices = OmegaConf.to_container(cfg.hydra.runtime.choices)
    plain = OmegaConf.to_container(cfg, resolve=False)
    plain.pop("hydra", None)
    setting, variant = key_of(plain, choices)
    return setting, freeze(variant)


def run_missing(
    roots: list[Path], sweeps: list[str], base: list[str], dry_run: bool = False, seeds: list[int] | None = None
) -> list[list[str]]:
    """Train, one after the other, every job of `sweeps` (with `base` overrides) that has no run yet; with
    `seeds`, every (job, seed) without a run of that seed (`seed=S` added to the job)."""
    if seeds and any(override_key(o) == "seed" for o in base):
        raise SystemExit("mtpp-tables: error: both --seeds and seed= in --extra; choose one")
    groups = scan_runs(roots)
    if seeds:
        have = {(g.setting, freeze(g.variant), seed) for g in groups for seed in g.seeds}
    else:
        have = {(g.setting, freeze(g.variant)) for g in groups}
    todo = []
    for name, ov in sweep_jobs(sweeps, base).items():
        swept = {override_key(o) for o in ov}
        job = [o for o in base if override_key(o) not in swept] + ov  # a swept key in `base` replaced its axis
        key = planned_key(job)
        for seed in seeds or [None]:
            want = key if seed is None else (*key, seed)
            if want not in have:  # also skips a job another sweep already plans (e.g. lane/ar in several)
                have.add(want)
                todo.append((name, job) if seed is None else (f"{name},seed={seed}", job + [f"seed={seed}"]))
    if todo:
        print(f"{len(todo)} missing job(s)" + (f" ({len(seeds)} seeds)" if seeds else ""), flush=True)
    stamp = time.strftime("%Y-%m-%d_%H-%M-%S")
    done = []
    for i, (name, ov) in enumerate(todo):
        safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in name)  # '=' and ',' break overrides
        run_dir = roots[0] / "report" / f"{stamp}_{i}_{safe}"
        cmd = [sys.executable, "-m", "mtpp.train", *ov, f"hydra.run.dir={run_dir}"]
        print(f"[{i + 1}/{len(todo)}] {' '.join(cmd)}", flush=True)
        if not dry_run:
            rc = subprocess.run(cmd).returncode
            if rc != 0:
                log.error("run failed (exit %d): %s", rc, " ".join(ov))
        done.append(ov)
    if not todo:
        print("nothing missing")
    return done


def score_trajectron(tpp: Path, mtpp: Path, root: Path, extra: list[str]) -> int:
    """Score a Trajectron++ and an MTPP predictions.npz on their common samples with mtpp.compare."""
    out = root / "compare" / time.strftime("report_%Y-%m-%d_%H-%M-%S")
    cmd = [
        sys.executable,
        "-m",
        "mtpp.compare",
        f"predictions={{Trajectron: '{tpp}', MTPP: '{mtpp}'}}",
        "baselines=[]",
        f"hydra.run.dir={out}",
        *extra,
    ]
    print(" ".join(cmd), flush=True)
    return subprocess.run(cmd).returncode


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="mtpp-tables",
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__,
    )
    p.add_argument("roots", nargs="*", type=Path, help="folders searched for runs (default: outputs multirun)")
    p.add_argument("--out", type=Path, default=Path("reports"), help="folder for tables.md / tables.csv")
    p.add_argument("--run-missing", action="store_true", help="train the jobs of --sweeps that have no run yet")
    p.add_argument(
        "--sweeps",
        nargs="+",
        default=list(MAIN_SWEEPS),
        help="conf/sweep files whose jobs --run-missing completes, or 'all' (default: decoding ablation)",
    )
    p.add_argument("--experiment", default=None, help="experiment=<name> for the --run-missing runs (e.g. quick)")
    p.add_argument("--extra", nargs="*", default=[], help="more Hydra overrides for the runs (data=..., debug=...)")
    p.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        default=None,
        help="with --run-missing: run each job with each of these seeds (seed=S), where that seed has no run yet",
    )
    p.add_argument("--dry-run", action="store_true", help="with --run-missing: print the commands only")
    p.add_argument(
        "--score-trajectron",
        nargs=2,
        type=Path,
        metavar=("TPP_NPZ", "MTPP_NPZ"),
        help="score two predictions.npz files on their common test samples (mtpp.compare) first",
    )
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    roots = args.roots or [Path("outputs"), Path("multirun")]
    base = ([f"experiment={args.experiment}"] if args.experiment else []) + list(args.extra)
    if args.score_trajectron:
        if score_trajectron(*args.score_trajectron, roots[0], list(args.extra)) != 0:
            sys.exit(2)
    if args.run_missing:
        run_missing(roots, args.sweeps, base, args.dry_run, args.seeds)
    if args.dry_run:
        return  # a dry run writes nothing
    md, csv = write_report(roots, args.out)
    print(f"wrote {md} and {csv}")


if __name__ == "__main__":
    main()
