"""The README's first-screen table (`<!-- results:headline -->`): a view of rows of the other results blocks.

It reads no run: each cell is copied from the table of a block already written into the docs (by mtpp.report.readme),
and each row names that block and the commit its stamp gives, so the headline says nothing its blocks do not show.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from mtpp.crossval import LABELS
from mtpp.report.results import BUDGET_RUNS, TPP_LABEL, TPP_MAP_LABEL

COLUMNS = ("ADE@6s", "FDE@1s", "FDE@3s", "FDE@6s")  # in every source block but crossval-seeds (no ADE@6s)


@dataclass(frozen=True)
class Row:
    block: str  # the block it is copied from
    data: str  # what the scenes are and how they were split
    label: str  # the method's row label in that block
    shown: str  # its name here
    seed: str | None = None  # crossval-seeds: the `seed` cell that starts so ("mean of")


RECIPE = LABELS["recipe"]
WORLD = "default synthetic world, test split"
FOLDS = "real scenes, leave-one-scene-out (train on 3, validate on 1)"  # Trajectron++'s folds (`--val fewest`)
REAL = "real scenes, leave-one-scene-out (train on 4)"  # mtpp.crossval's default folds
ROWS = (
    Row("compare-synthetic", WORLD, "MTPP", "MTPP, main job (`make run`, 12 epochs)"),
    Row("compare-synthetic", WORLD, BUDGET_RUNS["budget-mtpp-paper"], "MTPP paper-sized, equal budget"),
    Row("compare-synthetic", WORLD, BUDGET_RUNS["budget-mtpp-cpu"], "MTPP CPU-sized, equal budget"),
    Row("compare-synthetic", WORLD, TPP_LABEL, "Trajectron++, equal budget"),
    Row("compare-synthetic", WORLD, TPP_MAP_LABEL, "Trajectron++ with a map, equal budget"),
    Row("compare-synthetic", WORLD, "CV", "CV"),
    Row("compare-synthetic", WORLD, "LANE_CV", "LANE_CV"),
    Row("compare-real", FOLDS, "MTPP-recipe-LOSO", "MTPP, `experiment=real` (seed 0)"),
    Row("compare-real", FOLDS, "Trajectron++-real-LOSO", "Trajectron++, trained on the real scenes"),
    Row(
        "compare-real",
        FOLDS,
        "Trajectron++-synthetic-then-real-LOSO",
        "Trajectron++, pre-trained on the world, fine-tuned on the real scenes",
    ),
    Row("compare-real", FOLDS, "LANE_CV", "LANE_CV"),
    Row("compare-real", FOLDS, "CV", "CV"),
    Row("crossval-seeds", REAL, RECIPE, "MTPP, `experiment=real`", seed="mean of"),
)


def block_body(text: str, name: str) -> str | None:
    """The text of block `name` in a page, or None."""
    m = re.search(rf"<!-- results:{re.escape(name)} -->\n(.*?)<!-- /results:{re.escape(name)} -->", text, re.S)
    return m.group(1) if m else None


def _column(head: str) -> str:
    """`FDE 6s`, `FDE_6s` and `FDE@6s` are one column: `FDE@6s`."""
    m = re.fullmatch(r"(ADE|FDE)[ @_](\d)s", head)
    return f"{m.group(1)}@{m.group(2)}s" if m else head


def first_table(body: str) -> list[dict[str, str]]:
    """The rows of the block's first markdown table with a `method` column, as {column: cell} (bold removed)."""
    table: list[list[str]] = []
    for line in [*body.splitlines(), ""]:
        if line.startswith("|"):
            table.append([c.strip().replace("**", "") for c in line.strip().strip("|").split("|")])
            continue
        if table and "method" in table[0] and len(table) > 2:
            head = [_column(h) for h in table[0]]
            return [dict(zip(head, cells)) for cells in table[2:]]
        table = []
    return []


def commit_of(body: str) -> str:
    m = re.search(r"at commit `([^`]+)`", body)
    return m.group(1) if m else "unknown"


def _find(rows: list[dict[str, str]], row: Row) -> dict[str, str]:
    for r in rows:
        if r.get("method") == row.label and (row.seed is None or r.get("seed", "").startswith(row.seed)):
            return r
    raise SystemExit(f"mtpp: error: the headline's block {row.block} has no row {row.label!r}")


def render(bodies: dict[str, str], links: dict[str, str]) -> str:
    """Markdown: the headline table from the bodies of its source blocks ({name: text}), each linked to `links[name]`
    (the page that holds it); then where the real scenes come from, how they were split and what was chosen on them."""
    missing = sorted({r.block for r in ROWS} - set(bodies))
    if missing:
        raise SystemExit(f"mtpp: error: the headline needs the results blocks {', '.join(missing)}, absent")
    tables = {name: first_table(body) for name, body in bodies.items()}
    lines = [
        "| data | method | " + " | ".join(COLUMNS) + " | samples | from block (commit) |",
        "|---|---|" + "---:|" * (len(COLUMNS) + 1) + "---|",
    ]
    for row in ROWS:
        r = _find(tables[row.block], row)
        name = row.shown + (f", {r['seed']} seeds" if row.seed else "")
        cells = " | ".join(r.get(c, "–") for c in COLUMNS)
        where = f"[`{row.block}`]({links[row.block]}) (`{commit_of(bodies[row.block])}`)"
        lines.append(f"| {row.data} | {name} | {cells} | {r.get('samples', '–')} | {where} |")
    seeds = [r for r in tables["crossval-seeds"] if r.get("method") == RECIPE and r.get("seed", "").isdigit()]
    fde = sorted(float(r["FDE@6s"]) for r in seeds)
    folds = re.search(r"Folds \(test scene each\): ([^.;]+)", bodies["crossval"])
    scenes = folds.group(1).split(", ") if folds else []
    notes = [
        f"Metres; ADE/FDE@Ns: the mean/final displacement of the most probable path over/at N s, against the raw "
        f"annotations. The real scenes are {len(scenes)} nuScenes-mini scenes ({', '.join(scenes)}) in ScenarioNet "
        f"format; leave-one-scene-out: each fold tests on one scene and trains on the others (on all "
        f"{len(scenes) - 1}, or on {len(scenes) - 2} with the one of fewest samples held out for validation, as "
        f"Trajectron++'s folds), and the folds are pooled. The "
        f"recipe's design (its two speed bands, the grid of shrink multipliers, LANE_CV as its target) was chosen on "
        f"these same {len(scenes)} scenes, and the synthetic world was calibrated to them, so the real rows are not a "
        f"held-out benchmark; no full-nuScenes run is reported."
    ]
    if fde:
        notes.append(
            f"Over {len(fde)} training seeds (train on {len(scenes) - 1}) the recipe's FDE@6s runs from "
            f"{fde[0]:.2f} to {fde[-1]:.2f}."
        )
    real = {
        b: (_find(tables[b], Row(b, "", "CV", "")).get("samples"), commit_of(bodies[b]))
        for b in ("crossval", "compare-real")
    }
    if real["crossval"] != real["compare-real"]:
        notes.append(
            "`compare-real` scores {} samples at `{}`, `crossval` {} at `{}`: compare rows within a block, "
            "not across.".format(*real["compare-real"], *real["crossval"])
        )
    took = re.search(r"It took ([\d.]+ min)", bodies.get("main", ""))
    if took:
        notes.append(f"The main job (`make run`) took {took.group(1)} on the machine that made it (`main`).")
    table = "\n".join(lines)
    return (
        f"Copied from the blocks named in each row (`python -m mtpp.report.readme`).\n\n{table}\n\n{' '.join(notes)}\n"
    )
