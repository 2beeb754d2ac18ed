"""The learning-curve figure: val FDE@6s against training wall-clock minutes, one line per run (MTPP and
Trajectron++ runs alike, from their `val_curve.csv`; docs/training-budget.md), the lowest point of each marked (MTPP's
tested checkpoint; Trajectron++'s is chosen by val NLL, its run's `stop/best_step`).

    python -m mtpp.report.curves outputs/train/<run> outputs/tpp --out curves.png
    python -m mtpp.report.curves RUN_A RUN_B --labels "MTPP lane" "Trajectron++" --out curves.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mtpp.callbacks import VAL_CURVE, read_val_curve  # noqa: E402
from mtpp.errors import DataError, MTPPError  # noqa: E402
from mtpp.report.figures import save_figure  # noqa: E402

DPI = 90  # as mtpp.report.figures


def load_curve(run_dir: str | Path) -> list[dict]:
    """The validation points of a run folder (its val_curve.csv), at least one; a DataError naming the file if not."""
    path = Path(run_dir) / VAL_CURVE
    if not path.is_file():
        raise DataError(
            f"{path}: no learning curve in this run folder (MTPP and Trajectron++ runs write it while training)"
        )
    points = read_val_curve(path)
    if not points:
        raise DataError(f"{path}: the learning curve has no validation yet")
    return points


def method_of(run_dir: str | Path) -> str:
    """Trajectron++ for a folder of `python -m mtpp.baselines.trajectron train`, else MTPP (with its model and
    decoding choices where metrics.json gives them)."""
    run_dir = Path(run_dir)
    if (run_dir / "trajectron.json").is_file():
        return "Trajectron++"
    try:
        m = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        return "MTPP"
    choice = [m[k] for k in ("choice/model", "choice/decoding") if k in m]
    return f"MTPP {'/'.join(choice)}".strip()


def plot_curves(curves: dict[str, list[dict]], path: str | Path, dpi: int = DPI) -> dict[str, np.ndarray]:
    """One line per label (x wall minutes, y val FDE@6s), a star on its lowest point; returns what each line
    plots, label -> (N, 2) [minutes, FDE], read back from the figure."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    drawn = {}
    for label, points in curves.items():
        (line,) = ax.plot(
            [p["wall_minutes"] for p in points], [p["val_FDE_6s"] for p in points], marker=".", label=label
        )
        best = min(points, key=lambda p: p["val_FDE_6s"])
        ax.plot(best["wall_minutes"], best["val_FDE_6s"], marker="*", markersize=12, color=line.get_color())
        drawn[label] = np.stack([line.get_xdata(), line.get_ydata()], axis=1).astype(float)
    ax.set_xlabel("training wall clock (min, validations included)")
    ax.set_ylabel("val FDE@6s (m)")
    ax.set_title("Learning curves (star: lowest val FDE@6s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, path, dpi)
    return drawn


def labelled(runs: list[str], labels: list[str] | None) -> dict[str, list[dict]]:
    """label -> points of each run folder (labels default to the method and the folder's name)."""
    if labels and len(labels) != len(runs):
        raise DataError(f"--labels gives {len(labels)} names for {len(runs)} runs")
    names = labels or [f"{method_of(r)} ({Path(r).name})" for r in runs]
    if len(set(names)) != len(names):
        raise DataError(f"two runs have the same label ({names}); name them with --labels")
    return {name: load_curve(r) for name, r in zip(names, runs)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m mtpp.report.curves",
        description=__doc__.split("\n")[0],
        epilog=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("runs", nargs="+", help="run folders holding a val_curve.csv (MTPP or Trajectron++)")
    p.add_argument("--labels", nargs="+", default=None, help="one legend name per run (default: method and folder)")
    p.add_argument("--out", type=Path, default=Path("curves.png"))
    p.add_argument("--dpi", type=int, default=DPI)
    args = p.parse_args(argv)
    try:
        plot_curves(labelled(args.runs, args.labels), args.out, args.dpi)
    except MTPPError as e:
        print(f"mtpp: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    print(args.out)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
