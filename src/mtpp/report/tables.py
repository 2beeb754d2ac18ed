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
from mtpp.report.runs import Comparison, RunGroup, Setting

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


def horizon_cols(metric: str, horizons=HORIZONS) -> tuple[list[str], list[str]]:
    return [f"{metric}_{t}s" for t in horizons], [f"{metric} {t}s" for t in horizons]


def mark_best(group: Group, columns: list[str], higher_better: frozenset[str] = frozenset()) -> None:
    """Bold the best value of each column among the group's rows (ties on the shown 2 decimals all bold)."""
    for c in columns:
        shown = [(round(r.values[c], 2), r) for r in group.rows if r.values.get(c) is not None]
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
        return Row(label, {c: None for c in columns}, note=NOT_RUN, runs=0)
    return Row(label, {c: g.metrics.get(prefix + c) for c in columns}, runs=len(g.paths))


def _finish(table: Table) -> Table:
    for grp in table.groups:
        if grp.label != PAPER_LABEL:
            mark_best(grp, table.columns, table.higher_better)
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
        rows = [Row("Trajectron++", {k: c.methods[tpp[0]].get(p + k) for k in cols}, runs=1)]
        rows.append(
            Row("MTPP", {k: c.methods[mtpp[0]].get(p + k) for k in cols}, runs=1)
            if mtpp
            else Row("MTPP", {k: None for k in cols}, note="not in this comparison", runs=0)
        )
        if "CV" in c.methods:
            rows.append(Row("CV", {k: c.methods["CV"].get(p + k) for k in cols}, runs=1))
        parts = [c.data] + ([c.debug] if c.debug else []) + [f"{c.samples} matched samples"]
        t.groups.append(Group(f"ours ({', '.join(parts)})", rows))
        lines = budget_lines({tpp[0]: c.sources[tpp[0]]} if tpp[0] in c.sources else {})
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


def table_alpha(idx: RunIndex) -> Table:
    cols = ["ADE_6s", "FDE_6s", "minADE_3_6s", "minFDE_3_6s", "lane_acc"]
    t = Table(
        "alpha",
        "Loss weight alpha (alpha MSE + (1 - alpha) CE), MTPP (lanes, AR)",
        cols,
        ["ADE 6s", "FDE 6s", "minADE_3 6s", "minFDE_3 6s", "lane acc"],
        higher_better=frozenset({"lane_acc"}),
        note="The paper does not state its alpha. `python train.py -m sweep=alpha`.",
    )
    for s in idx.settings:
        found = sorted(idx.varying(s, ("alpha",), model="lane", decoding="ar"), key=lambda g: g.variant["alpha"])
        if len(found) > 1:
            t.groups.append(Group(s.label, [run_row(f"alpha = {g.variant['alpha']}", g, cols) for g in found]))
    return _finish(t)


def table_augmentation(idx: RunIndex) -> Table:
    cols = ["ADE_6s", "FDE_6s", "minADE_3_6s", "minFDE_3_6s"]
    t = Table(
        "augmentation",
        "Rotation augmentation and turn upsampling, MTPP (lanes, AR)",
        cols,
        ["ADE 6s", "FDE 6s", "minADE_3 6s", "minFDE_3 6s"],
        note="The paper uses both (24 rotations, turns upsampled) without an ablation. "
        "`python train.py -m sweep=augmentation` and `sweep=upsampling`.",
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
                    cols,
                )
                for g in found
            ]
            t.groups.append(Group(s.label, rows))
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


def _cell(row: Row, c: str) -> str:
    v = row.values.get(c)
    if v is None:
        return row.note or "–"
    s = f"{v:.2f}"
    return f"**{s}**" if c in row.bold else s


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
        out.append("| | method | " + " | ".join(t.headers) + " | runs |")
        out.append("|---|---|" + "---:|" * (len(t.headers) + 1))
        for g in t.groups:
            for i, r in enumerate(g.rows):
                runs = "–" if r.runs is None else str(r.runs)
                out.append(
                    f"| {g.label if i == 0 else ''} | {r.label} | "
                    + " | ".join(_cell(r, c) for c in t.columns)
                    + f" | {runs} |"
                )
        out.append("")
    return "\n".join(out)


CSV_COLUMNS = ("table", "group", "row", "column", "value", "bold", "note", "runs")


def render_csv(tables: list[Table]) -> str:
    """Long format: one line per (table, group, row, column) cell; value empty where missing."""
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
                        ]
                    )
    return buf.getvalue()
