"""The paper's Tables 1-5 (and a few more) from finished runs, beside the published numbers.

Builds `Table`s from `mtpp.report.runs` groups; `render_markdown` / `render_csv` write them. Best values are
bold per column within each group: the paper's rows as the paper bolds them, each of our settings apart.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field

from mtpp.metrics import HORIZONS_S as HORIZONS
from mtpp.report.paper import PAPER, PAPER_LABEL, paper_cells
from mtpp.report.runs import Comparison, RunGroup, Setting, budget

NOT_RUN = "not run"
MAIN_COLS = ("ADE", "FDE")
SHORT_H = (1, 3, 6)  # s, horizons of the extra tables


@dataclass
class Row:
    label: str
    values: dict[str, float | None]  # column -> value (None: missing)
    note: str = ""  # shown instead of missing values, e.g. "not run"
    runs: int | None = None  # runs averaged (None for the paper)
    bold: set[str] = field(default_factory=set)
    seeds: int | None = None  # distinct training seeds among the runs (None: not a run row)
    spread: dict[str, float] = field(default_factory=dict)  # column -> half the range over the seeds


@dataclass
class Group:
    label: str
    rows: list[Row]


@dataclass
class Table:
    id: str
    title: str
    columns: list[str]  # metric names without the split prefix, e.g. "FDE_6s"
    headers: list[str]
    groups: list[Group] = field(default_factory=list)
    note: str = ""
    higher_better: frozenset[str] = frozenset()
    digits: dict[str, int] = field(default_factory=dict)  # column -> decimals shown (default 2)
    seeds: bool = False  # markdown: a `seeds` column, and cells as mean ± spread


def horizon_cols(metric: str, horizons=HORIZONS) -> tuple[list[str], list[str]]:
    return [f"{metric}_{t}s" for t in horizons], [f"{metric} {t}s" for t in horizons]


def mark_best(
    group: Group, columns: list[str], higher_better: frozenset[str] = frozenset(), digits: dict[str, int] | None = None
) -> None:
    """Bold the best value of each column among the group's rows (ties on the shown decimals all bold)."""
    for c in columns:
        shown = [(round(r.values[c], (digits or {}).get(c, 2)), r) for r in group.rows if r.values.get(c) is not None]
        if len(shown) < 2:
            continue
        best = (max if c in higher_better else min)(v for v, _ in shown)
        for v, r in shown:
            if v == best:
                r.bold.add(c)


def paper_group(table: str, columns: list[str]) -> Group:
    rows = []
    for name in PAPER[table]:
        cells = paper_cells(table, name)
        rows.append(
            Row(name, dict(zip(columns, (v for v, _ in cells))), bold={c for c, (_, b) in zip(columns, cells) if b})
        )
    return Group(PAPER_LABEL, rows)


class RunIndex:
    """Look runs up by setting and variant; unnamed variant fields must equal the defaults."""

    def __init__(self, groups: list[RunGroup], defaults: dict):
        self.groups, self.defaults = groups, defaults
        self.settings = sorted({g.setting for g in groups}, key=lambda s: tuple(str(x) for x in vars(s).values()))

    def find(self, setting: Setting, **want) -> RunGroup | None:
        target = {**self.defaults, **want}
        for g in self.groups:
            if g.setting == setting and all(g.variant.get(k) == v for k, v in target.items()):
                return g
        return None

    def varying(self, setting: Setting, free: tuple[str, ...], **want) -> list[RunGroup]:
        """Runs of `setting` matching `want` and the defaults except in the `free` fields."""
        target = {k: v for k, v in {**self.defaults, **want}.items() if k not in free}
        return [
            g for g in self.groups if g.setting == setting and all(g.variant.get(k) == v for k, v in target.items())
        ]


def run_row(label: str, g: RunGroup | None, columns: list[str], prefix: str = "test/") -> Row:
    if g is None:
        return Row(label, {c: None for c in columns}, note=NOT_RUN, runs=0, seeds=0)
    spread = {c: v for c in columns if (v := g.spread(prefix + c)) is not None}
    values = {c: g.metrics.get(prefix + c) for c in columns}
    return Row(label, values, runs=len(g.paths), seeds=g.n_seeds, spread=spread)


def _finish(table: Table) -> Table:
    for grp in table.groups:
        if grp.label != PAPER_LABEL:
            mark_best(grp, table.columns, table.higher_better, table.digits)
    return table


def table_decoding(idx: RunIndex, metric: str, tid: str) -> Table:
    cols, heads = horizon_cols(metric)
    t = Table(tid, f"{metric} (m) of MTPP (lanes) trained with NAR vs AR", cols, heads, [paper_group(tid, cols)])
    for s in idx.settings:
        rows = [
            run_row("NAR", idx.find(s, model="lane", decoding="nar"), cols),
            run_row("AR", idx.find(s, model="lane", decoding="ar"), cols),
        ]
        if any(r.runs for r in rows):
            t.groups.append(Group(s.label, rows))
    return _finish(t)


def _is_trajectron(name: str) -> bool:
    n = name.lower()
    return "traj" in n or n in ("t++", "tpp")


def table_trajectron(idx: RunIndex, comparisons: list[Comparison], metric: str, tid: str) -> Table:
    cols, heads = horizon_cols(metric)
    from mtpp.report.trajectron import budget_lines

    t = Table(
        tid,
        f"{metric} (m) of Trajectron++ vs MTPP (lanes, AR)",
        cols,
        heads,
        [paper_group(tid, cols)],
        note="Matched groups are scored by mtpp.compare on the samples both methods cover; elsewhere "
        f"Trajectron++ is '{NOT_RUN}' (run `python -m mtpp.baselines.trajectron train`, then "
        "`python -m mtpp.report --score-trajectron TPP.npz MTPP.npz`).",
    )
    compared = set()
    for c in comparisons:
        tpp = [n for n in c.methods if _is_trajectron(n)]
        if not tpp:
            continue
        mtpp = [n for n in c.methods if "mtpp" in n.lower()]
        p = f"{c.split}/"
        # every learned row of the comparison (the first of each method is named as in the paper), then CV
        rows = [
            Row("Trajectron++" if i == 0 else n, {k: c.methods[n].get(p + k) for k in cols}, runs=1)
            for i, n in enumerate(tpp)
        ]
        rows += (
            [
                Row("MTPP" if i == 0 else n, {k: c.methods[n].get(p + k) for k in cols}, runs=1)
                for i, n in enumerate(mtpp)
            ]
            if mtpp
            else [Row("MTPP", {k: None for k in cols}, note="not in this comparison", runs=0)]
        )
        if "CV" in c.methods:
            rows.append(Row("CV", {k: c.methods["CV"].get(p + k) for k in cols}, runs=1))
        parts = [c.data] + ([c.debug] if c.debug else []) + [f"{c.samples} matched samples"]
        t.groups.append(Group(f"ours ({', '.join(parts)})", rows))
        lines = budget_lines({n: c.sources[n] for n in [*tpp, *mtpp] if n in c.sources})
        if lines:
            t.note += f"\n\nTraining budget of ours ({', '.join(parts)}):\n" + "\n".join(lines)
        compared.add(c.data)
    for s in idx.settings:
        g = idx.find(s, model="lane", decoding="ar")
        if g is not None and s.data not in compared:
            t.groups.append(
                Group(
                    s.label,
                    [Row("Trajectron++", {k: None for k in cols}, note=NOT_RUN, runs=0), run_row("MTPP", g, cols)],
                )
            )
    return _finish(t)


def table_ablation(idx: RunIndex) -> Table:
    cols, heads = horizon_cols("FDE")
    t = Table(
        "table5",
        "FDE (m) of MTPP without map, with map and with lanes (AR)",
        cols,
        heads,
        [paper_group("table5", cols)],
    )
    for s in idx.settings:
        rows = [
            run_row(label, idx.find(s, model=m, decoding="ar"), cols)
            for label, m in (("MTPP (w/o map)", "none"), ("MTPP (w/ map)", "map"), ("MTPP (w/ lane)", "lane"))
        ]
        if any(r.runs for r in rows):
            t.groups.append(Group(s.label, rows))
    return _finish(t)


def _short_cols(*metrics: str) -> tuple[list[str], list[str]]:
    cols, heads = [], []
    for m in metrics:
        c, h = horizon_cols(m, SHORT_H)
        cols += c
        heads += h
    return cols, heads


def table_baselines(idx: RunIndex) -> Table:
    cols, heads = _short_cols("ADE", "FDE")
    t = Table(
        "baselines",
        "Physics baselines beside MTPP (lanes, AR), same test samples",
        cols,
        heads,
        note="The paper reports no physics baselines.",
    )
    for s in idx.settings:
        g = idx.find(s, model="lane", decoding="ar")
        src = g or next(
            (x for x in idx.groups if x.setting == s and any(k.startswith("baseline/") for k in x.metrics)), None
        )
        if src is None:
            continue
        names = sorted({k.split("/")[1] for k in src.metrics if k.startswith("baseline/")})
        rows = [run_row("MTPP (lanes, AR)", g, cols)] + [
            Row(n.upper(), {c: src.metrics.get(f"baseline/{n}/test/{c}") for c in cols}, runs=len(src.paths))
            for n in names
        ]
        t.groups.append(Group(s.label, rows))
    return _finish(t)


# The sweep tables' columns: short and long horizon, best of 3, and the lane choice beside always-middle
SWEEP_COLS = ["ADE_1s", "FDE_3s", "FDE_6s", "minFDE_3_6s", "lane_acc", "lane_bacc"]
SWEEP_HEADS = ["ADE 1s", "FDE 3s", "FDE 6s", "minFDE_3 6s", "lane acc", "lane bacc"]
LANE_COLS = frozenset({"lane_acc", "lane_bacc"})
SWEEP_NOTE = (
    "Cells: mean over the seeds ± half their range ((max - min) / 2; runs of one seed are averaged first); "
    "`seeds`: distinct training seeds, `runs`: runs averaged. Lane acc: the most probable path is the labelled "
    "lane; lane bacc: its recall averaged over the labels present. *always middle*: choosing the middle lane on "
    "the same test samples (test/lane_acc_middle; balanced accuracy 1 / labels present); it predicts no path."
)


def middle_row(groups: list[RunGroup], prefix: str = "test/") -> Row:
    """The always-middle reference of the runs in `groups`: their test/lane_acc_middle and, where the lane label
    counts are logged, 1 / labels present (its balanced accuracy); a spread only if the runs' samples differ."""
    acc = [m[prefix + "lane_acc_middle"] for g in groups for m in g.runs if prefix + "lane_acc_middle" in m]
    bacc = []
    for m in (m for g in groups for m in g.runs):
        counts = [v for k, v in m.items() if k.startswith(prefix + "lane_labels_")]
        if counts and any(counts):
            bacc.append(1.0 / sum(1 for v in counts if v > 0))
    values: dict[str, float | None] = {c: None for c in SWEEP_COLS}
    spread = {}
    for c, vals in (("lane_acc", acc), ("lane_bacc", bacc)):
        if vals:
            values[c] = float(sum(vals) / len(vals))
            if max(vals) - min(vals) > 1e-9:
                spread[c] = (max(vals) - min(vals)) / 2
    return Row("always middle", values, runs=len(acc) or None, spread=spread)


def sweep_table(tid: str, title: str, note: str) -> Table:
    return Table(
        tid,
        title,
        list(SWEEP_COLS),
        list(SWEEP_HEADS),
        note=f"{note} {SWEEP_NOTE}",
        higher_better=LANE_COLS,
        digits={c: 3 for c in LANE_COLS},
        seeds=True,
    )


def add_sweep_group(t: Table, s: Setting, found: list[RunGroup], rows: list[Row]) -> None:
    """Our rows of one setting, the always-middle reference below them (where the runs log it), and the setting's
    budget in the note."""
    middle = middle_row(found)
    t.groups.append(Group(s.label, rows + ([middle] if any(v is not None for v in middle.values.values()) else [])))
    if (b := budget(found[0])) is not None:
        t.note += f"\n\nBudget of {s.label}: {b} (from the runs' .hydra/config.yaml)."


def table_alpha(idx: RunIndex) -> Table:
    t = sweep_table(
        "alpha",
        "Loss weight alpha (alpha MSE / mse_scale + (1 - alpha) CE), MTPP (lanes, AR)",
        "The paper does not state its alpha; it uses mse_scale 1 (MSE in m^2); mse_scale 100 = position_scale^2 "
        "normalises the MSE to O(1), the scale of the CE. `python train.py -m sweep=alpha`; the reduced runs: "
        "`python -m mtpp.report --run-missing --experiment tables --sweeps alpha --seeds 0 1` "
        "(experiment=tables: conf/experiment/tables.yaml).",
    )
    for s in idx.settings:
        found = sorted(
            idx.varying(s, ("alpha", "mse_scale"), model="lane", decoding="ar"),
            key=lambda g: (g.variant["mse_scale"], g.variant["alpha"]),
        )
        if len(found) > 1:
            rows = [
                run_row(f"alpha = {g.variant['alpha']:g}, mse_scale = {g.variant['mse_scale']:g}", g, SWEEP_COLS)
                for g in found
            ]
            add_sweep_group(t, s, found, rows)
    return _finish(t)


def table_augmentation(idx: RunIndex) -> Table:
    t = sweep_table(
        "augmentation",
        "Rotation augmentation and turn upsampling, MTPP (lanes, AR)",
        "The paper uses both (24 rotations, turns upsampled) without an ablation. "
        "`python train.py -m sweep=augmentation` and `sweep=upsampling`; the reduced runs: "
        "`python -m mtpp.report --run-missing --experiment tables --sweeps augmentation --seeds 0 1` "
        "(experiment=tables: conf/experiment/tables.yaml).",
    )
    for s in idx.settings:
        found = sorted(
            idx.varying(s, ("rotation", "turn_upsampling"), model="lane", decoding="ar"),
            key=lambda g: (not g.variant["rotation"], g.variant["turn_upsampling"]),
        )
        if len(found) > 1:
            rows = [
                run_row(
                    f"rotation {'on' if g.variant['rotation'] else 'off'}, turns x{g.variant['turn_upsampling']}",
                    g,
                    SWEEP_COLS,
                )
                for g in found
            ]
            add_sweep_group(t, s, found, rows)
    return _finish(t)


def table_multimodal(idx: RunIndex) -> Table:
    cols, heads = _short_cols("minADE_3", "minFDE_3")
    t = Table(
        "multimodal",
        "Best of the 3 paths (minADE_3 / minFDE_3, m)",
        cols,
        heads,
        note="The paper scores the most probable path only.",
    )
    for s in idx.settings:
        rows = []
        for m in ("none", "map", "lane"):
            for d in ("ar", "nar"):
                g = idx.find(s, model=m, decoding=d)
                if g is not None:
                    rows.append(run_row(f"MTPP ({m}, {d.upper()})", g, cols))
        if rows:
            t.groups.append(Group(s.label, rows))
    return _finish(t)


def build_tables(groups: list[RunGroup], comparisons: list[Comparison], defaults: dict) -> list[Table]:
    idx = RunIndex(groups, defaults)
    return [
        table_decoding(idx, "ADE", "table1"),
        table_decoding(idx, "FDE", "table2"),
        table_trajectron(idx, comparisons, "ADE", "table3"),
        table_trajectron(idx, comparisons, "FDE", "table4"),
        table_ablation(idx),
        table_baselines(idx),
        table_alpha(idx),
        table_augmentation(idx),
        table_multimodal(idx),
    ]


TITLES = {"table1": "Table 1", "table2": "Table 2", "table3": "Table 3", "table4": "Table 4", "table5": "Table 5"}


def _cell(t: Table, row: Row, c: str) -> str:
    v = row.values.get(c)
    if v is None:
        return row.note or "–"
    d = t.digits.get(c, 2)
    s = f"{v:.{d}f}"
    s = f"**{s}**" if c in row.bold else s
    return f"{s} ± {row.spread[c]:.{d}f}" if t.seeds and c in row.spread else s


def render_markdown(tables: list[Table]) -> str:
    out = [
        "# MTPP results beside the paper",
        "",
        "Generated by `python -m mtpp.report`. Metres; most probable path unless min_3. Bold: best per "
        "column within a group (the paper's rows as it bolds them).",
        "",
    ]
    for t in tables:
        out += [f"## {TITLES.get(t.id, t.id.capitalize())}: {t.title}", ""]
        if t.note:
            out += [t.note, ""]
        if not t.groups:
            out += [f"_No runs yet ({NOT_RUN})._", ""]
            continue
        extra = ["seeds", "runs"] if t.seeds else ["runs"]
        out.append("| | method | " + " | ".join(t.headers + extra) + " |")
        out.append("|---|---|" + "---:|" * (len(t.headers) + len(extra)))
        for g in t.groups:
            for i, r in enumerate(g.rows):
                counts = [r.seeds, r.runs] if t.seeds else [r.runs]
                out.append(
                    f"| {g.label if i == 0 else ''} | {r.label} | "
                    + " | ".join([_cell(t, r, c) for c in t.columns] + ["–" if n is None else str(n) for n in counts])
                    + " |"
                )
        out.append("")
    return "\n".join(out)


CSV_COLUMNS = ("table", "group", "row", "column", "value", "bold", "note", "runs", "seeds", "spread")


def render_csv(tables: list[Table]) -> str:
    """Long format: one line per (table, group, row, column) cell; value empty where missing; spread: half the
    range over the seeds (empty with fewer than two)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for t in tables:
        for g in t.groups:
            for r in g.rows:
                for c in t.columns:
                    v = r.values.get(c)
                    w.writerow(
                        [
                            t.id,
                            g.label,
                            r.label,
                            c,
                            "" if v is None else f"{v:.4f}",
                            int(c in r.bold),
                            r.note if v is None else "",
                            "" if r.runs is None else r.runs,
                            "" if r.seeds is None else r.seeds,
                            f"{r.spread[c]:.4f}" if c in r.spread else "",
                        ]
                    )
    return buf.getvalue()
