"""Resume a run with its own configuration: `python train.py hydra.run.dir=<run> ckpt_path=last`.

Before Hydra composes, the command line is merged into the run's saved `.hydra/overrides.yaml`: the run's
overrides come first, the command line may add keys or change the ones in `MAY_CHANGE` (the training budget,
logging); any other change (a different model, decoding, data or size) is a real conflict and ends in one
line. The resumed job writes its own Hydra files to `.hydra/resume-<n>/`, so the run's `.hydra/config.yaml` and
`overrides.yaml` are never overwritten, even by a failed attempt.
"""

from __future__ import annotations

from pathlib import Path

import yaml
from omegaconf import OmegaConf

from mtpp.cli import fail

# Keys (or key prefixes ending in ".") that a resume may change.
MAY_CHANGE = (
    "trainer.max_epochs",
    "trainer.max_steps",
    "trainer.max_time",
    "trainer.limit_",
    "trainer.val_check_",
    "trainer.log_every_n_steps",
    "trainer.enable_progress_bar",
    "trainer.accelerator",
    "trainer.devices",
    "ckpt_path",
    "test",
    "logger",
    "debug_tracebacks",
    "baseline_rows",
    "hydra.",
)


def _split(arg: str) -> tuple[str, str]:
    key, _, value = arg.partition("=")
    return key.lstrip("+~"), value


def _parsed(value: str):
    """A value as YAML reads it, so that true/True and 0.5/0.50 compare equal."""
    try:
        return yaml.safe_load(value)
    except yaml.YAMLError:
        return value


def _may_change(key: str) -> bool:
    return any(key == k or (k.endswith((".", "_")) and key.startswith(k)) for k in MAY_CHANGE)


def _saved_value(run_dir: Path, saved: list[str], key: str) -> str | None:
    """The run's value of `key`: its own override, else its config-group choice, else its composed config's."""
    own = dict(_split(a) for a in saved)
    if key in own:
        return own[key]
    try:
        choices = yaml.safe_load((run_dir / ".hydra" / "hydra.yaml").read_text())["hydra"]["runtime"]["choices"]
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        choices = {}
    if key in choices:
        return None if choices[key] is None else str(choices[key])
    try:
        value = OmegaConf.select(OmegaConf.load(run_dir / ".hydra" / "config.yaml"), key, default=None)
    except Exception:  # an unreadable saved config: Hydra will compose the resume from the overrides alone
        return None
    return None if value is None or OmegaConf.is_config(value) else str(value)


def resume_argv(argv: list[str]) -> list[str]:
    """argv (without the program) rewritten for a resume, or unchanged when it is not a resume of a saved run."""
    args = dict(_split(a) for a in argv if "=" in a and not a.startswith("-"))
    run_dir = args.get("hydra.run.dir")
    if args.get("ckpt_path") != "last" or not run_dir:
        return argv
    saved_file = Path(run_dir) / ".hydra" / "overrides.yaml"
    if not saved_file.is_file():
        return argv  # not a finished Hydra run folder: resolve_ckpt explains what is missing
    try:
        saved = [str(a) for a in (yaml.safe_load(saved_file.read_text()) or [])]
    except yaml.YAMLError as e:
        fail(f"{saved_file}: unreadable saved overrides ({e})")
    for a in argv:
        key, value = _split(a)
        theirs = None if _may_change(key) else _saved_value(Path(run_dir), saved, key)
        if theirs is not None and _parsed(theirs) != _parsed(value):
            fail(
                f"{a} conflicts with the run's own {key}={theirs} ({saved_file.parent}); a resume continues that "
                f"run: drop the override, or start a new run without ckpt_path=last"
            )
    given = {_split(a)[0] for a in argv}
    merged = [a for a in saved if _split(a)[0] not in given] + list(argv)
    n = len(list((Path(run_dir) / ".hydra").glob("resume-*")))
    return merged + [f"hydra.output_subdir=.hydra/resume-{n + 1}"]
