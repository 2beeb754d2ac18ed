"""How `make results` (`python -m mtpp.report.readme --run`) runs its steps (the list: mtpp.report.results):
`run_steps` runs them in order and reuses a finished step whose inputs did not change (its record:
mtpp.report.records), so the results can be made in parts, or in lanes (two processes running different steps, each
step locked while it runs); `plan` says what would run, `made_with` which code made them.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from mtpp.errors import ConfigError
from mtpp.fsutil import write_json_atomic
from mtpp.report import records
from mtpp.rundir import holder, is_held, lock, release

ROOT = Path("outputs/results")
BEST = re.compile(r"\{best(?::([\w-]+))?\}")  # {best} or {best:<step>}: that training step's best checkpoint


@dataclass(frozen=True)
class Step:
    name: str  # folder under ROOT
    argv: tuple[str, ...]  # the command, as a user types it ({best}: the main job's best checkpoint, {best:S} step S's)
    hydra: bool = True  # a Hydra app (its run folder is appended); plain CLIs name their outputs in argv
    reads: tuple[str, ...] = ()  # the steps whose folders it reads ({best}: main's checkpoint, {best:S}: S's)
    data: tuple[str, ...] = ()  # the ScenarioNet dataroots it reads (the synthetic world is made by the code)
    resumes: bool = False  # its tool finishes an interrupted run of the same inputs in its folder, keeping what it did
    threads: int | None = None  # OMP_NUM_THREADS of its process (None: torch's default, one per core)
    report: tuple[str, ...] | None = None  # mtpp.report's files its results depend on (None: the `scope` rule)

    def command(self) -> str:
        argv = [BEST.sub(lambda m: f"{ROOT}/{m.group(1) or 'main'}/checkpoints/<best>.ckpt", a) for a in self.argv]
        cmd = " ".join(shlex.quote(a) if any(c in a for c in " {}[]") else a for a in argv)
        env = f"OMP_NUM_THREADS={self.threads} " if self.threads else ""
        return env + cmd + (f" hydra.run.dir={ROOT / self.name}" if self.hydra else "")

    @property
    def scope(self) -> records.Scope:
        """The files of mtpp.report its code digest covers (records.code_digest): those it names (`report`), else every
        one if it runs a module of mtpp.report, else only those other modules import (records.SHARED)."""
        if self.report is not None:
            return self.report
        argv = list(self.argv)
        return "-m" in argv[:-1] and argv[argv.index("-m") + 1].startswith("mtpp.report")


def best_checkpoint(run: Path) -> Path:
    found = sorted((run / "checkpoints").glob("epoch*.ckpt"))
    if not found:
        raise SystemExit(f"mtpp: error: no best checkpoint under {run / 'checkpoints'}: run the main job first")
    return found[-1]


def record(name: str) -> dict | None:
    """The record of step `name` (`ROOT/<name>/.step.json`: written when it succeeded), or None."""
    return records.read(ROOT / name / records.RECORD)


def inputs(step: Step, code: str) -> dict:
    """What a step's results depend on: its command, the code (`code`: records.code_digest) and packages, the data
    it reads and the runs of the steps it reads (their records' run ids: an upstream run again is a new input)."""
    return {
        "argv": list(step.argv),
        "hydra": step.hydra,
        "threads": step.threads,
        "code": code,
        "packages": records.packages(),
        "data": {root: records.data_digest(root) for root in step.data},
        "reads": {name: (record(name) or {}).get("run") for name in step.reads},
    }


def _changed(rec: dict, now: dict) -> str | None:
    """Why the finished record `rec` does not match the inputs `now` (None if it does)."""
    old = rec.get("inputs") or {}
    if (old.get("argv"), old.get("hydra")) != (now["argv"], now["hydra"]):
        return "its command changed"
    if old.get("threads") != now["threads"]:
        return f"its threads changed (it ran on {old.get('threads') or 'the default'})"
    if old.get("code") != now["code"]:
        return f"the code changed (it was made at commit {(rec.get('code') or {}).get('commit', 'unknown')})"
    if old.get("packages") != now["packages"]:
        return f"the packages changed (it was made with {old.get('packages')})"
    for root, digest in now["data"].items():
        if (old.get("data") or {}).get(root) != digest:
            return f"the data in {root} changed"
    for name, run in now["reads"].items():
        if run is None:
            return f"its upstream step {name} has no record"
        if (old.get("reads") or {}).get(name) != run:
            return f"its upstream step {name} was made again since"
    if (old.get("data"), old.get("reads")) != (now["data"], now["reads"]):
        return "the data or steps it reads changed"
    return None


@dataclass(frozen=True)
class Decision:
    """What `run_steps` does with a step: reuse its finished folder, or run it (`resume`: in its folder as left)."""

    step: Step
    run: bool
    reason: str
    resume: bool = False


def decide(step: Step, code: str, rerun: set[str], fresh: bool = False) -> Decision:
    """Reuse `step` if its record matches its inputs (`code`: the code digest of its scope, records.code_digest);
    else run it afresh, or resume it where it was interrupted with the same inputs and its tool resumes
    (`step.resumes`). `rerun`: the steps run before it in this pass."""
    folder = ROOT / step.name
    if fresh:
        return Decision(step, True, "fresh: every step runs again")
    if up := next((name for name in step.reads if name in rerun), None):
        return Decision(step, True, f"its upstream step {up} runs before it")
    if (pid := _running(step.name)) is not None:
        return Decision(step, True, f"running now in another pass (pid {pid}); this pass is refused when it reaches it")
    now = inputs(step, code)
    rec = records.read(folder / records.RECORD)
    if rec is not None:
        why = _changed(rec, now)
        if why is not None:
            return Decision(step, True, why)
        made = f"made {rec.get('ended')} at commit {(rec.get('code') or {}).get('commit', 'unknown')}"
        return Decision(step, False, f"{made}, with the same command, code, packages, data and upstream runs")
    if not folder.exists():
        return Decision(step, True, "not run yet")
    started = records.read(folder / records.STARTED)
    if step.resumes and started is not None and started.get("digest") == records.digest(now):
        return Decision(step, True, "interrupted; resumed with the same inputs (its tool keeps what it finished)", True)
    return Decision(step, True, "interrupted (its folder has no record)")


def _check_order(steps: tuple[Step, ...]) -> None:
    """Every step a step reads comes before it, or is not in this pass and has a record that no other process is
    remaking (a lane's step that reads another lane's: run it when that one has finished)."""
    names = [st.name for st in steps]
    for i, st in enumerate(steps):
        for name in st.reads:
            if name in names[i + 1 :]:
                raise SystemExit(f"mtpp: error: step {st.name!r} reads step {name!r}, which comes after it")
            if name in names:
                continue
            if record(name) is None:
                raise SystemExit(
                    f"mtpp: error: step {st.name!r} reads step {name!r}, which has no record: run {name!r} first "
                    "(or in the same pass)"
                )
            if (pid := _running(name)) is not None:
                raise SystemExit(f"mtpp: error: step {st.name!r} reads step {name!r}, which pid {pid} is running now")


def _lock_dir(name: str) -> Path:
    return ROOT / ".running" / name  # outside the step's folder, which a rerun removes


def _running(name: str) -> int | None:
    """The pid of another process that holds step `name`'s lock now, or None."""
    folder = _lock_dir(name)
    return None if is_held(folder) else holder(folder)


def _codes(steps: tuple[Step, ...]) -> dict[records.Scope, str]:
    """The working tree's code digest of each scope of `steps`."""
    return {scope: records.code_digest(report=scope) for scope in {st.scope for st in steps}}


def plan(steps: tuple[Step, ...], fresh: bool = False) -> list[Decision]:
    """What `run_steps(steps, fresh)` would do with each step, and why; runs and writes nothing."""
    _check_order(steps)
    codes, rerun, out = _codes(steps), set(), []
    for step in steps:
        out.append(decide(step, codes[step.scope], rerun, fresh))
        if out[-1].run:
            rerun.add(step.name)
    return out


def print_plan(steps: tuple[Step, ...], fresh: bool = False) -> None:
    """One line per step: `reuse NAME: why` or `run NAME: why`."""
    for d in plan(steps, fresh):
        print(f"{'run' if d.run else 'reuse'} {d.step.name}: {d.reason}", flush=True)


def run_steps(steps: tuple[Step, ...], fresh: bool = False) -> None:
    """Run `steps` in order into ROOT, reusing each one whose record matches its inputs (`decide`; fresh: none). A
    step that runs has its folder removed first (unless it resumes); its record is written when it succeeds, so a
    failed or interrupted step has none. A failure is one line naming the step. Each step is locked while this pass
    holds it (from its decision to its end), so two passes can run different steps side by side, never the same."""
    _check_order(steps)
    ROOT.mkdir(parents=True, exist_ok=True)
    rerun: set[str] = set()
    for step in steps:
        try:
            lock(_lock_dir(step.name))  # another pass that runs or reuses this step now: a one-line error
        except ConfigError as e:
            raise SystemExit(f"mtpp: error: step {step.name!r}: {e}") from None
        code = records.code_digest(report=step.scope)
        d = decide(step, code, rerun, fresh)
        print(f"{'run' if d.run else 'reuse'} {step.name}: {d.reason}", flush=True)
        if d.run:
            rerun.add(step.name)
            _run(d, code)
        release(_lock_dir(step.name))


def _run(d: Decision, code: str) -> None:
    step, folder = d.step, ROOT / d.step.name
    if folder.exists() and not d.resume:
        print(f"removing {folder}", flush=True)
        shutil.rmtree(folder)
    now = inputs(step, code)
    started, t0 = datetime.now().astimezone().isoformat(timespec="seconds"), time.monotonic()
    write_json_atomic(folder / records.STARTED, {"digest": records.digest(now), "started": started})
    argv = [sys.executable if a == "python" else a for a in step.argv]
    argv = [BEST.sub(lambda m: str(best_checkpoint(ROOT / (m.group(1) or "main"))), a) for a in argv]
    if step.hydra:
        argv.append(f"hydra.run.dir={folder}")
    env = {**os.environ, "OMP_NUM_THREADS": str(step.threads)} if step.threads else None
    print("+", step.command(), flush=True)
    rc = subprocess.run(argv, env=env).returncode
    if rc != 0:
        raise SystemExit(
            f"mtpp: error: step {step.name!r} failed (exit code {rc}; no record, so it runs again): {step.command()}"
        )
    if records.code_digest(report=step.scope) != code:
        raise SystemExit(
            f"mtpp: error: step {step.name!r}: the code changed while it ran (no record, so it runs again)"
        )
    commit, head = records.head_code(report=step.scope)
    rec = {
        "step": step.name,
        "run": uuid.uuid4().hex,  # what the steps that read this one record as their input
        "digest": records.digest(now),
        "inputs": now,
        "command": argv,
        "code": {"commit": commit, "digest": code, "dirty": code != head},
        "started": started,
        "ended": datetime.now().astimezone().isoformat(timespec="seconds"),
        "seconds": round(time.monotonic() - t0, 1),
        "resumed": d.resume,  # seconds: this part only
    }
    write_json_atomic(folder / records.RECORD, rec)
    (folder / records.STARTED).unlink(missing_ok=True)


@dataclass(frozen=True)
class Made:
    """The code a set of finished steps was made with (for the README's stamps)."""

    commits: tuple[str, ...]  # the commits their records name, each once
    head: str  # HEAD's short commit
    current: bool  # every step has a record made with the code of HEAD's tree (its scope's: records.code_digest)
    dirty: bool  # some step was made with uncommitted code (its record's commit is not all of its code)
    missing: tuple[str, ...]  # the steps without a record

    @property
    def commit(self) -> str:
        """The commit to name: HEAD where every step was made with HEAD's code, else the records' commits."""
        return self.head if self.current else ", ".join(self.commits) or "unknown"


def made_with(steps: tuple[Step, ...]) -> Made:
    """The commits and code the records of `steps` name, against HEAD's."""
    heads = {scope: records.head_code(report=scope) for scope in {st.scope for st in steps} | {True}}
    head = heads[True][0]
    recs = {st.name: (st, record(st.name)) for st in steps}
    done = [(st, r) for st, r in recs.values() if r is not None]
    missing = tuple(name for name, (_, r) in recs.items() if r is None)
    commits = tuple(sorted({(r.get("code") or {}).get("commit", "unknown") for _, r in done}))
    current = not missing and all(
        heads[st.scope][1] is not None and (r.get("code") or {}).get("digest") == heads[st.scope][1] for st, r in done
    )
    return Made(commits, head, current, any((r.get("code") or {}).get("dirty") for _, r in done), missing)
