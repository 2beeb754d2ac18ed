"""The Trajectron++ part of the reports: the training budget written beside its rows, read from the run's summary.

`python -m mtpp.baselines.trajectron train` writes `trajectron.json` into its run folder, next to its
`predictions.npz`; `predict --out P.npz` writes `P.json` with the summary of the run it used; `crossval` writes one
summary over its folds. `budget_of(path)` finds the summary of a predictions file and `budget(summary)` says, in
one sentence, how it was trained (iterations, epochs, wall time, device, threads, why it stopped).
"""

from __future__ import annotations

import json
from pathlib import Path

STOPPED = {
    "plateau": "stopped at a validation-loss plateau",
    "max_iters": "stopped at its iteration cap",
    "max_minutes": "stopped at its wall-time cap",
}


def summary_of(predictions: str | Path) -> dict | None:
    """The trajectron.json (or <file>.json) that describes how a predictions file was made, if any."""
    p = Path(predictions)
    for cand in (p.with_suffix(".json"), p.parent / "trajectron.json"):
        if cand.is_file():
            try:
                return json.loads(cand.read_text())
            except (OSError, json.JSONDecodeError):
                return None
    return None


def _threads(n) -> str:
    return f"{n} thread{'s' if n != 1 else ''}"


def budget(s: dict) -> str:
    """One sentence: how a Trajectron++ predictions file was trained."""
    if "trained" in s:  # predict: the summary of the run it used, and the data it predicted
        return budget(s["trained"]) + f" (predicting with {s.get('ckpt', 'its best checkpoint')})"
    if "folds" in s:
        folds = s["folds"]
        stops = sorted({STOPPED.get(f["stopped"], str(f["stopped"])) for f in folds})
        return (
            f"leave-one-scene-out over {len(folds)} scenes (each fold trains on {len(folds[0]['train'])} scenes, "
            f"validates on 1, tests on 1): {s['iterations']:,} iterations in all, {s['seconds'] / 60:.1f} min "
            f"wall time on {s.get('device', 'cpu')} with {_threads(s.get('threads', '?'))}; folds {'; '.join(stops)}"
        )
    fit = s.get("fit", {})
    over = " ".join(s.get("overrides", [])) or "the default data"
    return (
        f"trained on the {s['train_samples']:,} training samples of `{over}` (batch {fit.get('batch_size', '?')}, "
        f"{s['epochs']:.1f} epochs): {s['iterations']:,} iterations, {s['seconds'] / 60:.1f} min wall time on "
        f"{s.get('device', 'cpu')} with {_threads(s.get('threads', '?'))}, {STOPPED.get(s['stopped'], s['stopped'])}; "
        f"best validation NLL {s['best_val_nll']:.2f} at iteration {s['best_iteration']:,}; learning curve from "
        f"train loss {s['first']['train_loss']:.2f} / val NLL {s['first']['val_nll']:.2f} (iteration "
        f"{s['first']['iteration']:,}) to {s['last']['train_loss']:.2f} / {s['last']['val_nll']:.2f}"
    )


def mtpp_training_of(predictions: str | Path) -> dict | None:
    """The metrics.json of the MTPP training whose checkpoint an eval.py predictions file was made with (the eval
    folder's .hydra/config.yaml names the checkpoint; its run folder holds the training's metrics.json), if any."""
    p = Path(predictions)
    config = p.parent / ".hydra" / "config.yaml"
    if not config.is_file():
        return None
    try:
        from omegaconf import OmegaConf

        ckpt = OmegaConf.load(config).get("ckpt_path")
        metrics = Path(str(ckpt)).parent.parent / "metrics.json" if ckpt else None
        return json.loads(metrics.read_text()) if metrics is not None and metrics.is_file() else None
    except (OSError, ValueError):
        return None


STOP_REASONS = {
    "plateau": "stopped at a val FDE@6s plateau",
    "time_cap": "stopped at its wall-time cap",
    "max_epochs": "ran its fixed epochs",
    "max_steps": "stopped at its step cap",
}


def mtpp_budget(m: dict) -> str:
    """One sentence: how an MTPP checkpoint was trained (metrics.json's `stop/` facts)."""
    cap = f", cap {m['stop/max_minutes']:.0f} min" if m.get("stop/max_minutes") else ""
    best = (
        f"; best val FDE@6s {m['stop/best_val_FDE_6s']:.2f} at step {m['stop/best_step']:,}"
        if m.get("stop/best_step") is not None
        else ""
    )
    return (
        f"{m['stop/steps']:,} steps ({m['stop/epochs']:.1f} epochs), {m['stop/wall_minutes']:.1f} min of training on "
        f"{m['stop/device']}{cap}, {STOP_REASONS.get(m['stop/reason'], m['stop/reason'])}{best}"
    )


def budget_lines(sources: dict[str, str]) -> list[str]:
    """`- **name**: budget` for every method of a comparison whose predictions file has a training summary (a
    Trajectron++ run's, or the `stop/` facts of the MTPP training of an eval.py file)."""
    out = []
    for name, path in sources.items():
        s = summary_of(path)
        try:
            if s is not None:
                out.append(f"- **{name}**: {budget(s)}.")
            elif (m := mtpp_training_of(path)) is not None and "stop/steps" in m:
                out.append(f"- **{name}**: {mtpp_budget(m)}.")
        except (KeyError, TypeError, ValueError):  # a summary of an older format: say nothing rather than guess
            continue
    return out
