"""Resume a run with its own configuration: `python train.py hydra.run.dir=<run> ckpt_path=last`.

Before Hydra composes, the command line is merged into the run's saved `.hydra/overrides.yaml`: the run's
overrides come first, the command line may add keys or change the ones in `MAY_CHANGE` (the training budget,
logging); any other change (a different model, decoding, data or size, or a config-group choice, such as an
`experiment=quick` the run was not made with) is a real conflict and ends in one line. The arguments are read by
Hydra's own parser, so a quoted `hydra.run.dir="<dir>"` (a path with a space or a comma) is the folder `<dir>`.
The resumed job writes its own Hydra files to `.hydra/resume-<n>/`, so the run's `.hydra/config.yaml` and
`overrides.yaml` are never overwritten, even by a failed attempt. `claim_run_dir` makes the run folder this
process's (one training at a time) and refuses a folder that holds a run to anything but its resume.
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

from mtpp.cli import fail
from mtpp.errors import ConfigError
from mtpp.rundir import holds_run, lock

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
MISSING = object()  # a key the run's saved files do not give
DDP_JOB = "hydra.job.name=train_ddp_process"  # how Lightning's DDP launcher names its child processes' Hydra jobs


def parse(argv: list[str]) -> list | None:
    """Hydra's own parse of the `key=value` arguments (quotes removed, numbers and lists read), or None where one is
    malformed (Hydra then reports it itself)."""
    try:
        return OverridesParser.create().parse_overrides([a for a in argv if not a.startswith("-")])
    except Exception:  # noqa: BLE001 - a malformed override: Hydra's own message
        return None


def ddp_child(argv: list[str]) -> bool:
    """A process Lightning's DDP launcher started for local rank 1.. (it reruns this command line, already merged by
    the rank-0 process, with `hydra.job.name=train_ddp_process_<rank>`, in the same run folder)."""
    return os.environ.get("LOCAL_RANK", "0") != "0" or any(a.startswith(DDP_JOB) for a in argv)


def _may_change(key: str) -> bool:
    return any(key == k or (k.endswith((".", "_")) and key.startswith(k)) for k in MAY_CHANGE)


def _saved_value(run_dir: Path, saved: dict, key: str):
    """The run's value of `key`: its own override, else its config-group choice (null for a group it left out,
    such as experiment), else its composed config's; MISSING where the run does not say."""
    if key in saved:
        return saved[key]
    try:
        choices = yaml.safe_load((run_dir / ".hydra" / "hydra.yaml").read_text())["hydra"]["runtime"]["choices"]
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        choices = {}
    if key in choices:
        return None if choices[key] is None else str(choices[key])
    try:
        value = OmegaConf.select(OmegaConf.load(run_dir / ".hydra" / "config.yaml"), key, default=None)
    except Exception:  # an unreadable saved config: Hydra will compose the resume from the overrides alone
        return MISSING
    return MISSING if value is None or OmegaConf.is_config(value) else value


def _text(value) -> str:
    return "null" if value is None else str(value)


def resume_argv(argv: list[str]) -> list[str]:
    """argv (without the program) rewritten for a resume, or unchanged when it is not a resume of a saved run (or a
    DDP child process, whose command line the rank-0 process rewrote already)."""
    overrides = parse(argv)
    if overrides is None or ddp_child(argv):
        return argv
    args = {o.key_or_group: o.value() for o in overrides}
    if args.get("ckpt_path") != "last" or not args.get("hydra.run.dir"):
        return argv
    run_dir = Path(str(args["hydra.run.dir"]))
    saved_file = run_dir / ".hydra" / "overrides.yaml"
    if not saved_file.is_file():
        return argv  # not a finished Hydra run folder: resolve_ckpt explains what is missing
    try:
        saved = [str(a) for a in (yaml.safe_load(saved_file.read_text()) or [])]
    except yaml.YAMLError as e:
        fail(f"{saved_file}: unreadable saved overrides ({e})")
    parsed = parse(saved)
    if parsed is None:
        fail(f"{saved_file}: unreadable saved overrides (Hydra cannot parse them)")
    theirs = {o.key_or_group: o.value() for o in parsed}
    for o in overrides:
        key = o.key_or_group
        value = None if o.is_delete() else o.value()
        run_value = MISSING if _may_change(key) else _saved_value(run_dir, theirs, key)
        if run_value is not MISSING and run_value != value:
            fail(
                f"{o.input_line} conflicts with the run's own {key}={_text(run_value)} ({saved_file.parent}); a "
                f"resume continues that run: drop the override, or start a new run without ckpt_path=last"
            )
    given = {o.key_or_group for o in overrides}
    merged = [a for a, o in zip(saved, parsed) if o.key_or_group not in given] + list(argv)
    n = len(list((run_dir / ".hydra").glob("resume-*")))
    return merged + [f"hydra.output_subdir=.hydra/resume-{n + 1}"]


def claim_run_dir(argv: list[str]) -> None:
    """train.py, before Hydra writes into the run folder: an explicit hydra.run.dir is locked for this process (one
    training at a time, mtpp.rundir.lock), and one that holds a run already is refused unless this is its resume
    (ckpt_path=last). A DDP child process works in its rank-0 process's folder, under that process's lock."""
    overrides = parse(argv)
    if overrides is None or ddp_child(argv) or {"-m", "--multirun"} & set(argv):
        return
    args = {o.key_or_group: o.value() for o in overrides}
    if not args.get("hydra.run.dir"):
        return  # a new outputs/<task>/<time>/ folder: locked inside the job (mtpp.stages.train)
    run_dir = Path(str(args["hydra.run.dir"]))
    try:
        lock(run_dir)
    except ConfigError as e:
        fail(str(e))
    if args.get("ckpt_path") != "last" and holds_run(run_dir):
        fail(
            f"hydra.run.dir={run_dir} holds a run already (its .hydra/config.yaml, checkpoints or metrics.json); "
            f"resume it with ckpt_path=last, or train into another folder"
        )
