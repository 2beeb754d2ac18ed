"""Metric tables as printed text: the markdown tables train.py and eval.py print (and the README's main block)."""

from __future__ import annotations


def metric_table(rows: dict[str, dict[str, float]], prefix: str = "test/") -> str:
    """Markdown table: one row per method, ADE and FDE at 1-6 s as columns."""
    from mtpp.metrics import HORIZONS_S  # torch, only when printing

    cols = [f"ADE_{t}s" for t in HORIZONS_S] + [f"FDE_{t}s" for t in HORIZONS_S]
    lines = ["| method | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for name, m in rows.items():
        vals = [m.get(prefix + c, float("nan")) for c in cols]
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    return "\n".join(lines)


def summary_table(metrics: dict[str, float], baseline_rows=()) -> str:
    """The table train.py prints after testing: MTPP, then each baseline scored on the same batches."""
    rows = {"MTPP": metrics}
    for name in baseline_rows or []:
        rows[str(name).upper()] = {
            k.split(f"baseline/{name}/", 1)[1]: v for k, v in metrics.items() if k.startswith(f"baseline/{name}/")
        }
    return metric_table(rows)
