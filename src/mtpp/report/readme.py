"""`python -m mtpp.report.readme [--run]` (`make results`): run the docs' result commands into fixed folders under
outputs/results/, then rewrite every results block of README.md and docs/*.md (PAGES: each block's page) from what
those runs wrote, and the README's headline from those blocks.

A block is the text between `<!-- results:NAME -->` and `<!-- /results:NAME -->`. Each one is regenerated with
the exact commands that made it and the commit (`code/commit` in the run's metrics.json / compare.json), so no
number in the docs is typed by hand. Without `--run`, the blocks are rebuilt from existing runs only. The steps
(their commands and folders) are mtpp.report.results', run by mtpp.report.pipeline; this module renders the
blocks.
"""

from __future__ import annotations

import argparse
import json
import os
import re
from pathlib import Path

from mtpp.crossval import GROUPS, LABELS
from mtpp.report import headline
from mtpp.report.pipeline import ROOT, made_with, print_plan, run_steps
from mtpp.report.realism import table as realism_table
from mtpp.report.results import (
    BLOCK_STEPS,
    CROSSVAL,
    CROSSVAL_ABLATIONS,
    CROSSVAL_SEEDS,
    STEPS,
    SWEEPS,
    TABLES,
    TPP_STEPS,
)
from mtpp.report.text import summary_table
from mtpp.report.trajectron import budget_lines

ALL_STEPS = (*STEPS, SWEEPS, TABLES)  # every step, in the order make results runs them (--tables: the last two)


def _read(path: Path) -> dict:
    if not path.is_file():
        raise SystemExit(f"mtpp: error: {path} not found: run `python -m mtpp.report.readme --run` (make results)")
    return json.loads(path.read_text())


def _stamp(meta: dict, commands: list[str], choices: bool = True, steps: tuple[str, ...] = ()) -> str:
    """The block's first line: the commit its runs name (`meta`), whether the code of HEAD's tree is theirs (the
    records of `steps`, the steps whose runs the block shows; none given: every step), and their commands."""
    commit = meta.get("code/commit", "unknown")
    dirty = " (with uncommitted changes)" if meta.get("code/dirty") else ""
    leak = " **LEAKS THE FUTURE (smoothing=track)**" if meta.get("choice/leaks_future") else ""
    how = (
        (f"; inputs `smoothing={meta.get('choice/smoothing', '?')}`, targets `{meta.get('choice/target', '?')}`{leak}")
        if choices
        else ""
    )
    cmds = "\n".join(commands)
    named = {st.name: st for st in ALL_STEPS}
    made = made_with(tuple(named[n] for n in steps) if steps else STEPS)  # were they made with HEAD's tree's code?
    same = ""
    if made.current and made.head != commit:  # e.g. a docs-only commit since: the code these steps run is HEAD's
        same = f" (HEAD `{made.head}` has the same code for these steps)"
    # a `text` fence: these are make results' own steps (tests/docs/test_docs_commands.py runs the ```bash blocks)
    return f"Made by `make results` at commit `{commit}`{same}{dirty}{how}. The steps:\n\n```text\n{cmds}\n```\n"


def processing_table(world: dict, real: dict) -> str:
    """Markdown: the processing report (`data/*` of metrics.json) of the default world beside the real scenes."""
    keys = ["tracks_vehicle", "tracks_not_vehicle", "candidates"]
    keys += sorted({k[5:] for m in (world, real) for k in m if k.startswith("data/dropped_")})
    keys += ["kept", "kept_moving", "samples_train", "samples_val", "samples_test"]
    lines = ["| step | default world | 5 real scenes |", "|---|---:|---:|"]
    for k in keys:
        vals = [m.get(f"data/{k}") for m in (world, real)]
        lines.append(f"| {k} | " + " | ".join("–" if v is None else f"{int(v):,}" for v in vals) + " |")
    return "\n".join(lines)


def blocks() -> dict[str, str]:
    """{block name: markdown} from the runs under ROOT."""
    runs = sorted((ROOT / SWEEPS.name).glob("report/*/metrics.json"))
    if runs:
        metas = [json.loads(p.read_text()) for p in runs]
        tpp = ROOT / "compare-synthetic" / "compare.json"  # Tables 3-4 (Trajectron++) come from that comparison
        metas += [json.loads(tpp.read_text())] if tpp.is_file() else []
        commits = sorted({m.get("code/commit", "unknown") for m in metas})
        meta = {**metas[0], "code/commit": ", ".join(commits), "code/dirty": any(m.get("code/dirty") for m in metas)}
        lines = (ROOT / "tables" / "tables.md").read_text().splitlines()
        first = next((i for i, line in enumerate(lines) if line.startswith("## ")), len(lines))
        table = "\n".join("####" + line[2:] if line.startswith("## ") else line for line in lines[first:])
        steps = {s.name: s for s in STEPS}
        before = [steps[n].command() for n in ("main", "eval-synthetic", "trajectron-synthetic", "compare-synthetic")]
        via = (
            (
                f"{len(runs)} training runs (Tables 1, 2, 5 and the extra tables); Tables 3-4 compare the main job's "
                f"MTPP with Trajectron++ on the samples of the synthetic comparison above."
            )
            if tpp.is_file()
            else f"{len(runs)} training runs."
        )
        made = (before if tpp.is_file() else []) + [SWEEPS.command(), TABLES.command()]
        made_by = (*(("main", "eval-synthetic", "trajectron-synthetic", "compare-synthetic") if tpp.is_file() else ()),)
        tables_block = _stamp(meta, made, steps=(*made_by, SWEEPS.name, TABLES.name)) + f"\n{via}\n\n" + table
    else:
        tables_block = None
    out = main_blocks() | realism_block() | compare_block("synthetic") | compare_block("real")
    if tables_block is not None:
        out["tables"] = tables_block
    return out | crossval_blocks() | speed_block()


def compare_block(kind: str) -> dict[str, str]:
    """The block `compare-<kind>` (synthetic: Tables 3-4 at equal budget; real): every method on the same samples,
    with how each learned row was trained (its budget)."""
    step = {s.name: s for s in STEPS}
    eval_step, cmp_step = step[f"eval-{kind}"], step[f"compare-{kind}"]
    res = _read(ROOT / cmp_step.name / "compare.json")
    n = int(next(iter(res["methods"].values()))[f"{res['split']}/samples"])
    cmds = [step["main"].command(), eval_step.command(), *(step[t].command() for t in TPP_STEPS[kind])]
    budget = budget_lines(res.get("sources", {}))
    budget = (
        "\nHow each learned row was trained (from its run's records: Trajectron++'s `trajectron.json`, "
        "MTPP's `metrics.json`):\n" + "\n".join(budget) + "\n"
        if budget
        else ""
    )
    return {
        f"compare-{kind}": _stamp(
            res, [*cmds, cmp_step.command()], steps=("main", eval_step.name, *TPP_STEPS[kind], cmp_step.name)
        )
        + f"\n{n} samples of the {res['split']} split, every method on the same ones.\n"
        + budget
        + "\n"
        + res["table"]
    }


def main_blocks() -> dict[str, str]:
    """The main job's block and the processing report (its samples, and those of the real scenes)."""
    main = _read(ROOT / "main" / "metrics.json")
    real = _read(ROOT / "eval-real" / "metrics.json")
    step = {s.name: s for s in STEPS}
    secs = main.get("run/seconds")
    took = f"It took {secs / 60:.1f} min on the machine that made it (data processing included).\n\n" if secs else ""
    both = [step["main"].command(), step["eval-real"].command()]
    return {
        "main": _stamp(main, [step["main"].command()], steps=("main",))
        + "\n"
        + took
        + summary_table(main, main.get("run/baseline_rows", [])),
        "processing": _stamp(main, both, steps=("main", "eval-real")) + "\n" + processing_table(main, real),
    }


def realism_block() -> dict[str, str]:
    realism = _read(ROOT / "realism" / "realism.json")
    command = next(st for st in STEPS if st.name == "realism").command()
    return {
        "realism": _stamp(realism, [command], choices=False, steps=("realism",))
        + "\nRaw annotations (no smoothing); the last column is the ratio the issue bounds.\n\n"
        + realism_table(realism["sources"], realism["reference"])
    }


def crossval_blocks() -> dict[str, str]:
    """The cross-validation blocks alone (`--only crossval crossval-seeds`: their runs are the slowest to make)."""
    out: dict[str, str] = {}
    cv = _read(ROOT / "crossval" / "crossval.json")
    secs = cv.get("seconds", {})
    took = ", ".join(f"{m} {sum(v for v in f.values() if v) / 60:.0f} min" for m, f in secs.items())
    pre = cv.get("pretrain_seconds")
    out["crossval"] = (
        _stamp(cv, [CROSSVAL.command()], steps=(CROSSVAL.name,))
        + f"\nFolds (test scene each): {', '.join(cv['folds']['recipe'])}"
        + (
            f"; no samples, so no fold: {', '.join(cv['scenes_without_samples'])}"
            if cv.get("scenes_without_samples")
            else ""
        )
        + ". Metres, most probable path, raw annotations. Training time per method, all folds (a "
        f"method's first fold includes a pre-training where it was the one to make it; the cache shares them): {took}"
        + (f"; the longest pre-training {pre / 60:.0f} min" if pre else "")
        + ".\n\n"
        + cv["table"]
    )
    ablations = ROOT / CROSSVAL_ABLATIONS.name / "crossval.json"
    if ablations.is_file():
        ab = _read(ablations)
        missing = [m for m in GROUPS["ablations"] if m not in ab["methods"]]
        out["crossval-ablations"] = (
            _stamp(ab, [CROSSVAL_ABLATIONS.command()], steps=(CROSSVAL_ABLATIONS.name,))
            + "\n"
            + ab["table"]
            + (f"\n\nNot run at this commit: {', '.join(missing)}." if missing else "")
        )
    else:  # the slowest step: said so, with its command, rather than numbers from other code
        out["crossval-ablations"] = (
            f"Not run at this commit (about 1.5 h on 2 cores): `{CROSSVAL_ABLATIONS.command()}`."
        )
    present = [st for st in CROSSVAL_SEEDS if (ROOT / st.name / "crossval.json").is_file()]
    if not present:
        return out  # no seed replicates run: no block
    missing = [st for st in CROSSVAL_SEEDS if st not in present]
    seeds = {0: cv} | {
        int(st.name.removeprefix("crossval-seed")): _read(ROOT / st.name / "crossval.json") for st in present
    }
    out["crossval-seeds"] = (
        _stamp(
            {
                **cv,
                "code/commit": ", ".join(
                    sorted({x for c in seeds.values() for x in str(c["code/commit"]).split(", ")})
                ),
            },
            [CROSSVAL.command(), *(st.command() for st in present)],
            steps=(CROSSVAL.name, *(st.name for st in present)),
        )
        + "\n"
        + seeds_table(seeds)
        + (
            "\n\nNot run at this commit: "
            + ", ".join(f"seed {st.name.removeprefix('crossval-seed')} (`{st.command()}`)" for st in missing)
            + "."
            if missing
            else ""
        )
    )
    return out


def speed_block() -> dict[str, str]:
    """The seed-0 recipe's folds by speed (loads their tested checkpoints and predicts: ~1 min); none without them."""
    recipe_runs = sorted((ROOT / CROSSVAL.name / "recipe").glob("*/metrics.json"))
    if not recipe_runs:
        return {}
    from mtpp.report.speed import report

    text = (
        f"Printed by `python -m mtpp.report.speed {ROOT / CROSSVAL.name / 'recipe'}` (the seed-0 "
        f"recipe's folds above, their tested checkpoints on their test samples).\n\n"
        + report([m.parent for m in recipe_runs])
    )
    return {"crossval-speed": text}


def seeds_table(seeds: dict[int, dict]) -> str:
    """Markdown: for each method of conf/crossval.yaml's group `seeds`, its pooled cross-validation row per training
    seed and their mean, then CV (the same on every seed: physics has no seed)."""
    cols = [("ADE", 1), ("FDE", 1), ("FDE", 2), ("FDE", 3), ("FDE", 4), ("FDE", 5), ("FDE", 6)]
    head = "| method | seed | " + " | ".join(f"{k}@{t}s" for k, t in cols) + " |"
    lines = [head, "|---|---:|" + "---:|" * len(cols)]

    def cells(r: dict) -> str:
        return " | ".join(f"{r[f'{k}_{t}s']:.2f}" for k, t in cols)

    for method in GROUPS["seeds"]:
        rows = {s: c["methods"][method]["MTPP"] for s, c in sorted(seeds.items()) if method in c["methods"]}
        for s, r in rows.items():
            lines.append(f"| {LABELS.get(method, method)} | {s} | {cells(r)} |")
        keys = [f"{k}_{t}s" for k, t in cols]  # the rows hold other entries too (lane_labels: a list)
        mean = {key: sum(r[key] for r in rows.values()) / len(rows) for key in keys}
        lines.append(f"| {LABELS.get(method, method)} | mean of {len(rows)} | {cells(mean)} |")
    cv_row = next(iter(seeds.values()))["methods"]["recipe"]["CV"]
    lines.append(f"| CV | – | {cells(cv_row)} |")
    return "\n".join(lines)


# blocks `--only` rewrites alone: their builder (the steps that make their runs: results.BLOCK_STEPS)
ONLY = {
    "main": main_blocks,
    "processing": main_blocks,
    "realism": realism_block,
    "compare-synthetic": lambda: compare_block("synthetic"),
    "compare-real": lambda: compare_block("real"),
    "crossval": crossval_blocks,
    "crossval-ablations": crossval_blocks,
    "crossval-speed": speed_block,
    "crossval-seeds": crossval_blocks,
}


# the page (relative to --root) that holds each block: make results rewrites every block in its own page
PAGES = {
    "headline": "README.md",
    "realism": "docs/data.md",
    "processing": "docs/data.md",
    "main": "docs/results.md",
    "compare-synthetic": "docs/results.md",
    "compare-real": "docs/results.md",
    "crossval": "docs/results.md",
    "crossval-seeds": "docs/results.md",
    "crossval-speed": "docs/results.md",
    "crossval-ablations": "docs/results.md",
    "tables": "docs/paper-tables.md",
}


def fill(text: str, new: dict[str, str], page: str = "README.md") -> str:
    for name, body in new.items():
        pat = re.compile(rf"(<!-- results:{re.escape(name)} -->\n).*?(<!-- /results:{re.escape(name)} -->)", re.S)
        if not pat.search(text):
            raise SystemExit(f"mtpp: error: {page} has no block <!-- results:{name} --> ... <!-- /results:{name} -->")
        text = pat.sub(lambda m, body=body: m.group(1) + body.rstrip() + "\n" + m.group(2), text)
    return text


def headline_block(root: Path, texts: dict[str, str] | None = None) -> dict[str, str]:
    """{"headline": markdown}, a view of the rows of the other blocks as `root`'s pages hold them (or `texts`, their
    new text by page): nothing is read from the runs."""
    texts = texts or {}
    bodies = {}
    for name, page in PAGES.items():
        text = texts.get(page)
        body = headline.block_body(text if text is not None else (root / page).read_text(), name)
        if name != "headline" and body is not None:
            bodies[name] = body
    here = Path(PAGES["headline"]).parent
    links = {name: os.path.relpath(page, here) for name, page in PAGES.items()}
    return {"headline": headline.render(bodies, links)}


def write_pages(root: Path, new: dict[str, str]) -> dict[str, str]:
    """Rewrite each block of `new` in its page under `root`; every page is checked before any is written, and each is
    written whole (a temporary file, then a rename). Returns {page: new text}."""
    unknown = [name for name in new if name not in PAGES]
    if unknown:
        raise SystemExit(f"mtpp: error: no page for the blocks {', '.join(unknown)} (mtpp.report.readme.PAGES)")
    texts = {}
    for page in dict.fromkeys(PAGES[name] for name in new):
        path = root / page
        if not path.is_file():
            raise SystemExit(f"mtpp: error: {path} not found: it holds the blocks of PAGES")
        texts[page] = fill(path.read_text(), {k: v for k, v in new.items() if PAGES[k] == page}, page)
    for page, text in texts.items():
        tmp = (root / page).with_suffix(".md.tmp")
        tmp.write_text(text)
        tmp.replace(root / page)
    return texts


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="mtpp-results", description=__doc__.split("\n")[0])
    p.add_argument(
        "--run",
        action="store_true",
        help=f"run the steps into {ROOT}, reusing each finished one whose command, code, packages, data and upstream "
        f"steps are unchanged (pipeline.run_steps); all of them on 2 cores, in two one-thread lanes, about 7 h (the "
        f"Makefile's `results` target lists each step's time)",
    )
    p.add_argument("--fresh", action="store_true", help="with --run: rerun every step, reusing none")
    p.add_argument(
        "--dry-run", action="store_true", help="print which steps --run would reuse or run, and why; run nothing"
    )
    p.add_argument(
        "--tables",
        action="store_true",
        help="with --run: also the sweeps (Tables 1, 2 and 5, alpha and augmentation: 36 runs, 2 seeds, ~1 h on one "
        "thread) and the tables step",
    )
    p.add_argument("--root", type=Path, default=Path("."), help="the folder of README.md and docs/ (see PAGES)")
    p.add_argument(
        "--headline",
        action="store_true",
        help="rewrite the README's headline only, from the blocks the docs hold now (reads no run)",
    )
    p.add_argument(
        "--only",
        nargs="+",
        choices=list(ONLY),
        help="rewrite these blocks only, from their runs alone (the other blocks stay as they are); with --run, "
        "run only their steps (reused where unchanged) (the cross-validations ~3 h, the realism report ~1 min)",
    )
    p.add_argument(
        "--steps",
        nargs="+",
        choices=[st.name for st in ALL_STEPS],
        metavar="STEP",
        help="with --run or --dry-run: these steps only, in the pipeline's order (the steps they read must have "
        "finished), and rewrite no block; two such passes can run side by side on different steps (lanes)",
    )
    args = p.parse_args(argv)
    named = {st.name: st for st in STEPS}
    if args.steps:
        if not (args.run or args.dry_run) or args.only or args.headline:
            raise SystemExit("mtpp: error: --steps selects steps to run: give it with --run or --dry-run alone")
        steps = tuple(st for st in ALL_STEPS if st.name in args.steps)
    elif args.only:  # their steps only, each once
        steps = tuple(dict.fromkeys(named[n] for b in args.only for n in BLOCK_STEPS[b]))
    else:
        steps = STEPS + ((SWEEPS, TABLES) if args.tables else ())
    if args.dry_run:
        print_plan(steps, fresh=args.fresh)
        return
    if args.fresh and not args.run:
        raise SystemExit("mtpp: error: --fresh reruns steps: give it with --run")
    if args.run:
        run_steps(steps, fresh=args.fresh)
    if args.steps:
        print(f"ran the steps {', '.join(st.name for st in steps)}; the blocks are rewritten by `make results`")
        return
    if args.headline:
        new = {}
    elif args.only:
        new = {k: v for b in dict.fromkeys(args.only) for k, v in ONLY[b]().items() if k in args.only}
    else:
        new = blocks()
    texts = write_pages(args.root, new)
    write_pages(args.root, headline_block(args.root, texts))  # the headline is a view of the blocks just written
    pages = ", ".join(dict.fromkeys([*(PAGES[k] for k in new), PAGES["headline"]]))
    print(f"rewrote the blocks {', '.join([*new, 'headline'])} in {pages} under {args.root}")


if __name__ == "__main__":
    main()
