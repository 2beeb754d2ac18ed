"""Every shell command of the docs works as written (issue 18).

The fenced shell blocks of README.md, docs/*.md, sweeps/README.md and benchmarks/README.md are parsed at test
time, so a new command is picked up automatically. Each command is looked up in COMMANDS, an explicit table
of `pattern -> Run(tiny overrides to append) | Skip(reason)`:

- a command no entry matches FAILS (`test_every_documented_command_is_handled`): add it to the table;
- a Run command is executed in a subprocess, from a temporary working folder (nothing is written into the
  checkout), with a tiny override set appended (debug=tiny, 1 epoch, one shared tiny world and cache), and
  FAILS when it exits with a code other than 0 or when its comment's "N runs" / "N jobs" is wrong;
- a Skip command is not run in CI, for the reason given (a GPU, Slurm, the network, a benchmark, ...); its
  Hydra composition is still checked where it has one (`test_documented_multirun_composes`).

Placeholders (`outputs/train/<time>`, ...) and stand-in data roots (`/data/sets/nuscenes`, ...) are replaced by
the artefacts of ONE tiny run made at module set-up (PLACEHOLDERS). The count of commands run vs skipped, with
the reasons, is printed at the end of the pytest session and written to `docs_commands_summary.md` in pytest's
temporary folder (or to $MTPP_DOCS_SUMMARY).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOC_FILES = [
    "README.md",
    *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")),
    "sweeps/README.md",
    "benchmarks/README.md",
]
SCENARIONET = Path(
    os.environ.get("MTPP_SCENARIONET_DIR", ROOT.parent / "shared" / "data" / "nuscenes-mini-scenarionet")
)
BIN = Path(sys.executable).parent  # the venv's bin/, for make


# --------------------------------------------------------------------------------------------------------------
# Parsing the markdown
# --------------------------------------------------------------------------------------------------------------

SHELL_LANGS = {"bash", "sh", "shell", "console", "zsh"}
# An untagged block is shell when it starts with a `$ ` prompt, or when each line starts with one of these programs.
KNOWN_HEAD = re.compile(r"^(\$ |(\.venv/bin/)?(python3?|make|pip|mtpp-[\w-]+|tensorboard|git|bash)(\s|$))")
FENCE = re.compile(r"^(\s*)(`{3,}|~{3,})\s*([\w+-]*)")


@dataclass
class DocCommand:
    command: str  # one logical line: continuations joined, the trailing comment removed
    comment: str  # the text after `#` ("" if none)
    where: list[str] = field(default_factory=list)  # "file:line" of every occurrence

    @property
    def id(self) -> str:
        return self.where[0]


def _split_comment(line: str) -> tuple[str, str]:
    """`cmd args  # comment` -> ("cmd args", "comment"); a `#` inside quotes or inside a word is kept."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip(), line[i + 1 :].strip()
    return line.rstrip(), ""


def _shell_blocks(text: str):
    """(first line number, [lines], console?) of every fenced shell block."""
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, lang = m.group(2), m.group(3).lower()
        body, start = [], i + 2
        i += 1
        while i < len(lines) and not lines[i].strip().startswith(fence[0] * len(fence)):
            body.append(lines[i])
            i += 1
        i += 1
        stripped = [b.strip() for b in body if b.strip() and not b.strip().startswith("#")]
        if not stripped:
            continue
        console = lang == "console" or stripped[0].startswith("$ ")  # `$ ` prompts: the rest is output
        if lang in SHELL_LANGS or (not lang and (console or all(KNOWN_HEAD.match(s) for s in stripped))):
            yield start, body, console


def parse_commands(files=DOC_FILES, root: Path = ROOT) -> list[DocCommand]:
    """Every command of the fenced shell blocks of `files`, identical commands merged (first occurrence kept)."""
    found: dict[str, DocCommand] = {}
    for name in files:
        path = root / name
        if not path.is_file():
            continue
        for start, body, console in _shell_blocks(path.read_text()):
            j = 0
            while j < len(body):
                lineno, raw = start + j, body[j].strip()
                j += 1
                if console:
                    if not raw.startswith("$ "):
                        continue  # program output
                    raw = raw[2:]
                if not raw or raw.startswith("#"):
                    continue
                parts, comments = [], []
                while True:
                    code, comment = _split_comment(raw)
                    if comment:
                        comments.append(comment)
                    if code.endswith("\\") and j < len(body):
                        parts.append(code[:-1].strip())
                        raw = body[j].strip()
                        j += 1
                        continue
                    parts.append(code.strip())
                    break
                command = " ".join(p for p in parts if p)
                if not command:
                    continue
                doc = found.setdefault(command, DocCommand(command, " ".join(comments)))
                doc.where.append(f"{name}:{lineno}")
    return list(found.values())


# --------------------------------------------------------------------------------------------------------------
# The table: pattern -> what CI does with the command
# --------------------------------------------------------------------------------------------------------------

TRAIN_TINY = [
    "debug=tiny",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=1",
    "trainer.limit_val_batches=1",
    "trainer.limit_test_batches=1",
    "logger=csv",
    "paths.data_dir={data}",
]
EVAL_TINY = ["debug=tiny", "paths.data_dir={data}"]
# Documented stand-ins -> this module's artefacts (longest first). The synthetic world is written in the exact
# nuScenes on-disk format and read by the devkit, so it stands in for a nuScenes dataroot.
PLACEHOLDERS = {
    "outputs/train/<time>/checkpoints/last.ckpt": "{ckpt}",
    "outputs/eval/<time>/predictions.npz": "{predictions}",
    "outputs/train/<time>": "{run}",
    "data/worlds/<world>": "{world}",
    "../shared/data/nuscenes-mini-scenarionet": "{scenarionet}",
    "/data/sets/nuscenes": "{world}",
    "/data/nuscenes": "{world}",
    "/tmp/world": "{tmp}/world",
}


@dataclass(frozen=True)
class Run:
    """Run in CI with `append` after the documented arguments (`{data}`, `{world}`, ... are filled in)."""

    append: tuple[str, ...] = ()
    note: str = ""  # what the appended overrides change, when more than size
    timeout: int = 240
    env: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class Skip:
    """Not run in CI, for this reason."""

    reason: str


REASON_GPU = "needs a GPU (trainer=gpu)"
REASON_SLURM = "submits jobs to a Slurm cluster (hydra/launcher=submitit_slurm)"
REASON_PIP = "installs from PyPI (network); the Makefile installs the `sweep` extra that holds it"
REASON_BENCH = (
    "a benchmark (minutes at paper sizes, timings are never asserted); the fast paths' correctness "
    "is tested in tests/ (lanes, models, predictor, preprocessing)"
)

# First match wins; patterns are searched in the command (continuations joined, comment removed).
COMMANDS: list[tuple[str, Run | Skip]] = [
    (r"^make test$", Skip("runs the whole quick test suite, which contains this test (CI runs it: .ci/run)")),
    (r"hydra/launcher=submitit_slurm", Skip(REASON_SLURM)),
    (r"\btrainer=(gpu|ddp)\b", Skip(REASON_GPU)),
    (r"^pip install ", Skip(REASON_PIP)),
    (r"^tensorboard ", Skip("starts the TensorBoard server, which runs until stopped")),
    (r"(^|/)python3? benchmarks/bench_\w+\.py\b", Skip(REASON_BENCH)),
    (r"^lscpu\b", Skip("prints the benchmark machine's CPU model (not an mtpp command)")),
    (r"^make run$", Run(append=("ARGS=" + " ".join(TRAIN_TINY + ["hydra.run.dir={out}"]),))),
    (
        r"^python train\.py -m .*hydra/launcher=joblib",
        Run(
            append=(*TRAIN_TINY, "model.alpha=0.3,0.7", "hydra.sweep.dir={multirun}"),
            note="2 of the 5 alpha values (sweeps/README's replace-the-grid form): 2 parallel job processes",
        ),
    ),
    (r"^python train\.py -m ", Run(append=(*TRAIN_TINY, "hydra.sweep.dir={multirun}"))),
    (
        r"^python train\.py experiment=real ",
        Run(
            append=(
                *TRAIN_TINY,
                'pretrain.overrides=["data=synthetic","debug=tiny","test=false"]',
                "hydra.run.dir={out}",
            ),
            note="its pre-training tiny too (pretrain.overrides)",
        ),
    ),
    (r"^python train\.py ", Run(append=(*TRAIN_TINY, "hydra.run.dir={out}"))),
    (r"^python eval\.py ", Run(append=(*EVAL_TINY, "hydra.run.dir={out}"))),
    (r"^python -m mtpp\.compare ", Run(append=(*EVAL_TINY, "hydra.run.dir={out}"))),
    (r"^python -m mtpp\.export_challenge ", Run()),
    (r"^python -m mtpp\.report .*--dry-run", Run()),
    (
        r"^python -m mtpp\.report --run-missing --experiment tables$",
        Run(
            append=("--extra", *TRAIN_TINY),
            note="its 4 jobs trained for real, tiny (--extra debug=tiny ...)",
            timeout=420,
        ),
    ),
    (
        r"^python -m mtpp\.report (\S+ )*--run-missing ",
        Run(
            append=("--dry-run",),
            note="with --dry-run appended, the plan only (its jobs train for minutes each; "
            "README's `--experiment tables` command trains its jobs for real, tiny)",
        ),
    ),
    (
        r"^python -m mtpp\.report\.curves ",
        Skip(
            "needs finished MTPP and Trajectron++ runs; tests/unit/test_curves.py draws the figure from hand-made "
            "curve files and checks the CLI"
        ),
    ),
    (r"^python -m mtpp\.report\.braking ", Run()),
    (r"^python -m mtpp\.report( |$)", Run()),
    (
        r"^python -m mtpp\.baselines\.trajectron train ",
        Run(
            append=("--max-iters", "2", "--val-every", "1", "--batch-size", "16", "--threads", "1", *EVAL_TINY),
            note="2 iterations on the tiny world (the later flags win)",
        ),
    ),
    (r"^mtpp-world ", Run(append=("--scenes", "2"))),
    (r"^mtpp-data ", Run()),
    (
        r"^python -m mtpp\.crossval ",
        Skip(
            "trains 2 methods x 4 folds for minutes each; tests/integration/test_finetune.py runs the command with "
            "tiny folds"
        ),
    ),
    (
        r"^python -m mtpp\.ensemble ",
        Skip("needs finished crossval runs of several seeds; tests/integration/test_ensemble.py runs it on tiny ones"),
    ),
    (
        r"^python -m mtpp\.report\.realism default ",
        Skip("reads the full default world (~30 s); tests/unit/test_realism.py runs the same command on a small world"),
    ),
]


def handler(command: str) -> Run | Skip | None:
    for pattern, action in COMMANDS:
        if re.search(pattern, command):
            return action
    return None


DOCS = parse_commands()
RUN = [d for d in DOCS if not isinstance(handler(d.command), Skip)]  # and the unhandled, which fail
SKIPPED = [d for d in DOCS if isinstance(handler(d.command), Skip)]
RESULTS: dict[str, tuple[str, float]] = {}  # command -> ("ok" | "failed" | "skipped: ...", seconds)


def documented_count(comment: str) -> int | None:
    """The N of "N runs" / "N jobs" in a command's comment."""
    m = re.search(r"\b(\d+) (?:jobs|runs)\b", comment)
    return int(m.group(1)) if m else None


# --------------------------------------------------------------------------------------------------------------
# Turning a documented command into argv
# --------------------------------------------------------------------------------------------------------------


def _fill(text: str, ctx: dict[str, str]) -> str:
    return re.sub(
        r"\{(data|world|run|ckpt|predictions|scenarionet|tmp|out|multirun)\}", lambda m: ctx[m.group(1)], text
    )


def _placeholders_of(command: str) -> str:
    """The command with every documented stand-in replaced by its `{field}`."""
    for key in sorted(PLACEHOLDERS, key=len, reverse=True):
        command = command.replace(key, PLACEHOLDERS[key])
    return command


def to_argv(command: str, action: Run, ctx: dict[str, str]) -> tuple[list[str], Path]:
    """argv (the program resolved to this interpreter / venv) and the working folder."""
    command = _placeholders_of(command)
    left = re.findall(r"<[\w .|-]+>", command)
    assert not left, f"unknown placeholder(s) {left} in {command!r}: add them to PLACEHOLDERS"
    assert not re.search(r"(\s|^)(\||&&|\|\||;|>|<)(\s|$)", command), (
        f"{command!r} is a shell pipeline: give it its own entry in COMMANDS"
    )
    argv = [_fill(t, ctx) for t in shlex.split(command)] + [_fill(t, ctx) for t in action.append]
    cwd = Path(ctx["work"])
    head = argv[0]
    if head in ("python", "python3", ".venv/bin/python"):
        argv[0] = sys.executable
        if len(argv) > 1 and not argv[1].startswith("-") and (ROOT / argv[1]).is_file():
            argv[1] = str(ROOT / argv[1])  # train.py, eval.py: the checkout's scripts, run from the temporary folder
    elif head.startswith("mtpp-"):
        argv[0:1] = console_script(head)
    elif head == "make":
        # the checkout's Makefile with this interpreter's venv; -o: do not (re)install
        argv[1:1] = ["-C", str(ROOT), "-o", ".venv/.installed", f"BIN={BIN}"]
        cwd = ROOT
    else:
        raise AssertionError(f"{command!r}: no way to run {head!r}; add a Skip with the reason to COMMANDS")
    return argv, cwd


def console_script(name: str) -> list[str]:
    """argv that runs the checkout's entry point `name` (pyproject.toml [project.scripts]) with this interpreter,
    as the installed console script would: an entry point that moved is tested before the venv is reinstalled
    (tests/integration/test_packaging.py checks the installed scripts of a built wheel)."""
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert name in scripts, f"{name} is not a console script of pyproject.toml ({', '.join(sorted(scripts))})"
    module, fn = scripts[name].split(":")
    return [sys.executable, "-c", f"import sys; sys.argv[0] = {name!r}; from {module} import {fn}; sys.exit({fn}())"]


# One intra-op thread per command: on a small shared CI machine, torch's second thread spin-waits for a busy
# core and a tiny run takes 4x longer (18 s vs 4.6 s for `train.py debug=tiny` on 2 cores).
THREADS = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def run_argv(
    argv: list[str], cwd: Path, timeout: int, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess:
    return subprocess.run(
        argv, cwd=cwd, capture_output=True, text=True, timeout=timeout, env={**os.environ, **THREADS, **(env or {})}
    )


def _tail(r: subprocess.CompletedProcess, n: int = 3000) -> str:
    return f"exit {r.returncode}\n--- stdout ---\n{r.stdout[-n:]}\n--- stderr ---\n{r.stderr[-n:]}"


def slug(doc: DocCommand) -> str:
    return re.sub(r"[^\w.-]+", "_", doc.id)


# --------------------------------------------------------------------------------------------------------------
# Dry composition of a multirun (Hydra's own basic-sweeper expansion, no job is run)
# --------------------------------------------------------------------------------------------------------------


def multirun_jobs(args: list[str], config: str = "train") -> list[list[str]]:
    """The job overrides `python train.py -m <args>` launches, each job composed once (it must compose)."""
    from hydra import compose, initialize_config_dir
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from mtpp.cli import CONF_DIR

    parser = OverridesParser.create()
    parsed = parser.parse_overrides(args)
    fixed = [a for a, o in zip(args, parsed) if not o.is_sweep_override()]
    task = [a for a, o in zip(args, parsed) if not o.key_or_group.startswith("hydra")]  # what Hydra sweeps over
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config, overrides=fixed, return_hydra_config=True)
        params = cfg.hydra.sweeper.get("params") or {}
        grid = [f"{k}={v}" for k, v in params.items()] + task
        jobs = BasicSweeper.split_arguments(parser.parse_overrides(grid), None)[0]
        for job in jobs:
            compose(config, overrides=job)
    return jobs


# --------------------------------------------------------------------------------------------------------------
# Module set-up: one tiny world, one cache, one tiny checkpoint and its predictions, shared by every command
# --------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ctx(tmp_path_factory) -> dict[str, str]:
    base = tmp_path_factory.mktemp("docs-commands")
    data, work = base / "data", base / "work"
    work.mkdir()
    run = work / "outputs" / "train" / "setup"
    t0 = time.monotonic()
    r = run_argv(
        [
            sys.executable,
            str(ROOT / "train.py"),
            "experiment=quick",
            *[_fill(a, {"data": str(data)}) for a in TRAIN_TINY],
            f"hydra.run.dir={run}",
        ],
        work,
        300,
    )
    assert r.returncode == 0, "module set-up: the tiny main run failed\n" + _tail(r)
    ckpt = run / "checkpoints" / "last.ckpt"
    ev = work / "outputs" / "eval" / "setup"
    r = run_argv(
        [
            sys.executable,
            str(ROOT / "eval.py"),
            f"ckpt_path={ckpt}",
            "debug=tiny",
            f"paths.data_dir={data}",
            f"hydra.run.dir={ev}",
        ],
        work,
        300,
    )
    assert r.returncode == 0, "module set-up: eval.py of the tiny checkpoint failed\n" + _tail(r)
    worlds = sorted((data / "worlds").glob("world-*"))
    assert len(worlds) == 1, worlds
    RESULTS["(module set-up: tiny train + eval)"] = ("ok", time.monotonic() - t0)
    return {
        "data": str(data),
        "work": str(work),
        "tmp": str(base),
        "run": str(run),
        "ckpt": str(ckpt),
        "predictions": str(ev / "predictions.npz"),
        "world": str(worlds[0]),
        "scenarionet": str(SCENARIONET),
    }


class _Summary:
    """Prints the count of documented commands run vs skipped at the end of the pytest session."""

    def pytest_terminal_summary(self, terminalreporter):
        terminalreporter.write_sep("-", "documented commands (tests/docs/test_docs_commands.py)")
        for line in summary_lines():
            terminalreporter.write_line(line)


@pytest.fixture(scope="module", autouse=True)
def _summary(request):
    name = "mtpp-docs-commands-summary"
    if not request.config.pluginmanager.has_plugin(name):
        request.config.pluginmanager.register(_Summary(), name)
    yield


def summary_lines() -> list[str]:
    by_reason: dict[str, list[DocCommand]] = defaultdict(list)
    for d in SKIPPED:
        by_reason[handler(d.command).reason].append(d)
    ran = [d for d in RUN if RESULTS.get(d.command, ("",))[0] == "ok"]
    failed = [d for d in RUN if RESULTS.get(d.command, ("",))[0] == "failed"]
    not_yet = [d for d in RUN if d.command not in RESULTS]
    runtime_skip = [d for d in RUN if RESULTS.get(d.command, ("",))[0].startswith("skipped")]
    occurrences = sum(len(d.where) for d in DOCS)
    lines = [
        f"{len(DOCS)} documented commands ({occurrences} occurrences in {', '.join(DOC_FILES)}): "
        f"{len(RUN)} run in CI, {len(SKIPPED)} not run in CI",
        f"  this session: {len(ran)} ran and passed, {len(failed)} failed, {len(runtime_skip)} skipped at run "
        f"time, {len(not_yet)} not run (deselected)",
    ]
    total = sum(s for _, s in RESULTS.values())
    if RESULTS:
        lines.append(f"  subprocess wall time: {total:.0f} s")
    for d in runtime_skip:
        lines.append(f"  skipped at run time: {d.id} {d.command}: {RESULTS[d.command][0]}")
    for d in RUN:
        action = handler(d.command)
        if isinstance(action, Run) and action.note:
            lines.append(f"  run, {action.note}: {d.id}")
    for reason, docs in by_reason.items():
        lines.append(f"  not run ({len(docs)}): {reason}")
        for d in docs:
            lines.append(f"      {d.id}: {d.command}")
    return lines


# --------------------------------------------------------------------------------------------------------------
# The tests
# --------------------------------------------------------------------------------------------------------------


def test_the_docs_have_commands():
    assert len(DOCS) >= 20, [d.command for d in DOCS]  # the parser found the blocks
    assert any(d.command == "make run" for d in DOCS)


def test_every_documented_command_is_handled():
    """A command of the docs that COMMANDS neither runs nor skips with a reason fails here."""
    unhandled = [f"{d.id}: {d.command}" for d in DOCS if handler(d.command) is None]
    assert not unhandled, "documented commands neither run nor skipped; add them to COMMANDS:\n" + "\n".join(unhandled)


def test_every_table_entry_is_used():
    """No stale entry: each pattern of COMMANDS matches a documented command it decides."""
    used = {id(handler(d.command)) for d in DOCS}
    stale = [pattern for pattern, action in COMMANDS if id(action) not in used]
    assert not stale, f"COMMANDS entries that match no documented command: {stale}"


def test_parsing_handles_comments_continuations_and_placeholders(tmp_path):
    (tmp_path / "a.md").write_text(
        "text\n```bash\n# a comment line\npython train.py a=1 \\\n    b='x # y'   # a comment (2 runs)\n\n"
        "python eval.py baseline=cv   # or ca | ctrv\n```\n```\nsrc/\n  layout\n```\n"
        "```python\np = Predictor()\n```\n```\n.venv/bin/python benchmarks/bench_lanes.py  # lanes\n```\n"
        "```\n$ lscpu | head\noutput line\n```\n```sh\npython eval.py baseline=cv\n```\n"
    )
    docs = parse_commands(["a.md"], root=tmp_path)
    assert [(d.command, d.comment) for d in docs] == [
        ("python train.py a=1 b='x # y'", "a comment (2 runs)"),
        ("python eval.py baseline=cv", "or ca | ctrv"),
        (".venv/bin/python benchmarks/bench_lanes.py", "lanes"),
        ("lscpu | head", ""),
    ]
    assert docs[0].where == ["a.md:4"] and docs[1].where == ["a.md:7", "a.md:24"]  # the same command, merged
    assert documented_count(docs[0].comment) == 2 and documented_count("one after the other") is None
    assert handler("rm -rf outputs") is None  # an unknown command is not handled (and fails the test above)
    argv, _ = to_argv(
        "python eval.py x=outputs/train/<time>/checkpoints/last.ckpt",
        Run(append=("d={data}",)),
        {"work": "/w", "data": "/d", "ckpt": "/c.ckpt"},
    )
    assert argv == [sys.executable, str(ROOT / "eval.py"), "x=/c.ckpt", "d=/d"]
    with pytest.raises(AssertionError, match="unknown placeholder"):
        to_argv("python eval.py x=outputs/<nope>/y", Run(), {"work": "/w"})


@pytest.mark.parametrize("doc", RUN, ids=[d.id for d in RUN])
def test_documented_command_runs(doc: DocCommand, ctx):
    action = handler(doc.command)
    assert action is not None, f"{doc.id}: {doc.command!r} is neither run nor skipped: add it to COMMANDS"
    if "{scenarionet}" in _placeholders_of(doc.command) and not SCENARIONET.is_dir():
        RESULTS[doc.command] = (f"skipped: {SCENARIONET} is absent", 0.0)
        pytest.skip(f"the ScenarioNet pickles are not at {SCENARIONET} (set MTPP_SCENARIONET_DIR)")
    work = Path(ctx["work"])
    local = {**ctx, "out": str(work / "outputs" / "docs" / slug(doc)), "multirun": str(work / "multirun" / slug(doc))}
    argv, cwd = to_argv(doc.command, action, local)
    t0 = time.monotonic()
    RESULTS[doc.command] = ("failed", 0.0)
    r = run_argv(argv, cwd, action.timeout, dict(action.env))
    seconds = time.monotonic() - t0
    assert r.returncode == 0, f"{', '.join(doc.where)}: `{doc.command}` failed\nran: {shlex.join(argv)}\n{_tail(r)}"

    expected = documented_count(doc.comment)
    if "-m" in argv and "train.py" in " ".join(argv):  # a multirun: one metrics.json per job of the grid
        args = argv[argv.index("-m") + 1 :]
        jobs = multirun_jobs(args)
        done = sorted(Path(local["multirun"]).glob("*/metrics.json"))
        assert len(done) == len(jobs), f"{doc.id}: {len(jobs)} jobs planned, {len(done)} metrics.json written"
        if expected is not None:
            assert len(jobs) == expected, f"{doc.id}: the comment says {expected}, the sweep has {len(jobs)} jobs"
    if argv[1:3] == ["-m", "mtpp.report"] and "--run-missing" in argv:
        planned = [int(n) for n in re.findall(r"^\[\d+/(\d+)\]", r.stdout, flags=re.M)]
        n = planned[0] if planned else 0
        if expected is not None:
            assert n == expected, f"{doc.id}: the comment says {expected} jobs, the command plans {n}\n{r.stdout}"
        if "--dry-run" not in argv:  # report --run-missing logs a failed job but exits 0: count the results
            runs = list((work / "outputs" / "report").glob("*/metrics.json"))
            assert n > 0 and len(runs) >= n, f"{doc.id}: {n} jobs planned, {len(runs)} metrics.json\n{_tail(r)}"
    if argv[0].endswith("mtpp-world"):
        assert (work / "world.png").is_file()
    if "eval.py" in " ".join(argv[:2]):
        assert (Path(local["out"]) / "predictions.npz").is_file()
    RESULTS[doc.command] = ("ok", seconds)


MULTIRUNS = [d for d in DOCS if re.match(r"^python train\.py -m ", d.command)]


@pytest.mark.parametrize("doc", MULTIRUNS, ids=[d.id for d in MULTIRUNS])
def test_documented_multirun_composes(doc: DocCommand):
    """Every documented sweep, skipped ones included (GPU, Slurm), composes job by job, and its comment's job
    count is right (a dry composition: Hydra's basic-sweeper expansion, nothing is run)."""
    import importlib.util

    args = shlex.split(_fill(_placeholders_of(doc.command), defaultdict(lambda: "/placeholder")))[3:]
    for launcher, module in (
        ("joblib", "hydra_plugins.hydra_joblib_launcher"),
        ("submitit_slurm", "hydra_plugins.hydra_submitit_launcher"),
    ):
        if f"hydra/launcher={launcher}" in args and importlib.util.find_spec(module) is None:
            pytest.skip(f"{module} is not installed (pip install -e '.[sweep]'; make install does)")
    jobs = multirun_jobs(args)
    assert jobs, doc.command
    expected = documented_count(doc.comment)
    if expected is not None:
        assert len(jobs) == expected, f"{doc.id}: the comment says {expected}, the sweep has {len(jobs)} jobs"


def test_sweep_values_on_the_command_line_replace_the_grid():
    """sweeps/README: `model.alpha=0.2,0.4` replaces the alpha values of sweep=alpha; a new key adds an axis."""
    jobs = multirun_jobs(["sweep=alpha", "model.alpha=0.2,0.4", "model.mse_scale=1"])
    assert sorted(o for j in jobs for o in j if o.startswith("model.alpha=")) == ["model.alpha=0.2", "model.alpha=0.4"]
    assert len(multirun_jobs(["sweep=alpha", "model.alpha=0.2,0.4"])) == 4  # x the grid's 2 mse_scale values
    assert len(multirun_jobs(["sweep=ablation", "seed=1,2,3"])) == 9
    documented = "-m sweep=alpha model.alpha=0.2,0.4 model.mse_scale=1"
    assert documented in (ROOT / "sweeps" / "README.md").read_text()


def test_cuda_install_command_splits_the_torch_spec_from_its_index(tmp_path):
    """README's CUDA install (`make install TORCH_SPEC=... TORCH_INDEX=...`): pip gets one requirement and a
    separate --index-url (a whole "torch --index-url ..." string is one invalid requirement to pip)."""
    readme = (ROOT / "README.md").read_text()
    m = re.search(r"`(make install [^`]*TORCH_INDEX=[^`]*)`", readme)
    assert m, "README no longer documents the CUDA install with TORCH_INDEX"
    args = shlex.split(m.group(1))[1:]
    r = run_argv(["make", "-n", "-B", "-C", str(ROOT), f"VENV={tmp_path / 'venv'}", *args], ROOT, 60)
    assert r.returncode == 0, _tail(r)
    line = next(ln for ln in r.stdout.splitlines() if "pip install" in ln and "torch" in ln and "-e" not in ln)
    tokens = shlex.split(line)
    reqs = tokens[tokens.index("install") + 1 :]
    assert "--index-url" in reqs and reqs[reqs.index("--index-url") + 1].startswith("https://download.pytorch.org/")
    assert all(" " not in t for t in reqs), reqs  # every requirement is one token


def test_a_failed_run_leaves_no_empty_run_folder(tmp_path):
    """A run that fails before it wrote anything (here: a wrong dataroot) removes its outputs/train/<time>/."""
    r = run_argv(
        [sys.executable, str(ROOT / "train.py"), "data=nuscenes", f"data.dataroot={tmp_path / 'missing'}"],
        tmp_path,
        300,
    )
    assert r.returncode == 2 and "mtpp: error:" in r.stderr, _tail(r)
    assert list((tmp_path / "outputs" / "train").iterdir()) == []


def test_summary(tmp_path_factory):
    """Writes the count of documented commands run vs skipped (with reasons); also printed at the session end."""
    lines = summary_lines()
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(os.environ.get("MTPP_DOCS_SUMMARY") or tmp_path_factory.getbasetemp() / "docs_commands_summary.md")
    out.write_text(text)
    counts = {
        "commands": len(DOCS),
        "run": len(RUN),
        "skipped": len(SKIPPED),
        "skip_reasons": {d.command: handler(d.command).reason for d in SKIPPED},
        "run_notes": {d.command: handler(d.command).note for d in RUN if handler(d.command) is not None},
    }
    out.with_suffix(".json").write_text(json.dumps(counts, indent=1))
    assert len(RUN) + len(SKIPPED) == len(DOCS)
