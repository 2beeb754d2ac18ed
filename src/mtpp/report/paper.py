"""The paper's published numbers (nuScenes), copied from the .tex; a trailing "*" marks a cell the paper bolds.

Source: /work/shared/paper/mtpp-paper.tex, Tables 1-5 (tab:ADE_mtpp_mode, tab:FDE_mtpp_mode, tab:ADE, tab:FDE,
tab:ablation_fde). Columns are 1 s ... 6 s, metres. Note the paper bolds only NAR's 0.26 at 1 s in Table 1
although AR reads 0.26 too (a tie after rounding); we keep its bolding as published.
"""

from __future__ import annotations

PAPER_LABEL = "paper (nuScenes)"

PAPER: dict[str, dict[str, tuple[str, ...]]] = {
    # Table 1: ADE results of different methods (MTPP with lanes, trained with NAR / AR)
    "table1": {
        "NAR": ("0.26*", "0.48", "0.84", "1.38", "2.10", "3.00"),
        "AR": ("0.26", "0.45*", "0.69*", "0.99*", "1.35*", "1.77*"),
    },
    # Table 2: FDE results of different methods
    "table2": {
        "NAR": ("0.32*", "0.88", "1.92", "3.55", "5.78", "8.57"),
        "AR": ("0.34", "0.76*", "1.39*", "2.20*", "3.22*", "4.39*"),
    },
    # Table 3: ADE results of each model
    "table3": {
        "Trajectron++": ("0.09*", "0.34*", "0.46*", "0.80*", "1.24*", "1.79"),
        "MTPP": ("0.26", "0.45", "0.69", "0.99", "1.35", "1.77*"),
    },
    # Table 4: FDE results of each model
    "table4": {
        "Trajectron++": ("0.09*", "0.71*", "1.15*", "2.14*", "3.49", "5.20"),
        "MTPP": ("0.34", "0.76", "1.39", "2.20", "3.22*", "4.39*"),
    },
    # Table 5: FDE of MTPP without map, with map, with lane (ablation)
    "table5": {
        "MTPP (w/o map)": ("0.29*", "0.65*", "1.50", "2.35", "3.55", "4.51"),
        "MTPP (w/ map)": ("0.29*", "0.70", "1.34*", "2.21", "3.26", "4.46"),
        "MTPP (w/ lane)": ("0.34", "0.76", "1.39", "2.20*", "3.22*", "4.39*"),
    },
}


def paper_cells(table: str, row: str) -> list[tuple[float, bool]]:
    """[(value, bold)] of one published row, 1 s ... 6 s."""
    return [(float(c.rstrip("*")), c.endswith("*")) for c in PAPER[table][row]]
