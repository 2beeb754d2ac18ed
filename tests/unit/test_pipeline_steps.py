"""`make results` resumes by step (mtpp.report.pipeline.run_steps): a finished step is reused unless its inputs (its
command, the code, the data, the runs of the steps it reads) changed; a failed or interrupted step has no record."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys

import pytest

from mtpp.report import pipeline, records, results

# A fake step (the script tmp/step.py): counts its runs in COUNT (outside the results), writes TAG into
# FOLDER/out.txt and FOLDER/seen.txt (appended: what an interrupted run left), and fails (exit 3) while FAIL exists.
SCRIPT = """
import pathlib, sys
count, folder, tag, fail = sys.argv[1:5]
count, folder, fail = pathlib.Path(count), pathlib.Path(folder), pathlib.Path(fail)
count.parent.mkdir(parents=True, exist_ok=True)
count.write_text((count.read_text() if count.exists() else "") + "x")
folder.mkdir(parents=True, exist_ok=True)
with open(folder / "seen.txt", "a") as f:
    f.write(tag)
if fail.exists():
    sys.exit(3)
(folder / "out.txt").write_text(tag)
"""


@pytest.fixture
def root(tmp_path, monkeypatch):
    """ROOT in tmp_path, and the code digest and HEAD (commit, its code digest) the test sets."""
    code = {"digest": "d1", "head": ("c1", "d1")}
    monkeypatch.setattr(pipeline, "ROOT", tmp_path / "results")
    monkeypatch.setattr(records, "code_digest", lambda repo=None, report=True: code["digest"])
    monkeypatch.setattr(records, "head_code", lambda repo=None, report=True: code["head"])
    return tmp_path, code


def fake(tmp, name, tag="a", **kw) -> pipeline.Step:
    (tmp / "step.py").write_text(SCRIPT)
    argv = (
        "python",
        str(tmp / "step.py"),
        str(tmp / "counts" / name),
        str(tmp / "results" / name),
        tag,
        str(tmp / "fail"),
    )
    return pipeline.Step(name, argv, hydra=False, **kw)


def runs(tmp, name) -> int:
    path = tmp / "counts" / name
    return len(path.read_text()) if path.exists() else 0


def test_finished_step_is_reused(root, capsys):
    tmp, _ = root
    step = fake(tmp, "a")
    pipeline.run_steps((step,))
    pipeline.run_steps((step,))
    assert runs(tmp, "a") == 1
    out = capsys.readouterr().out.splitlines()
    assert re.fullmatch(
        r"reuse a: made \S+ at commit c1, with the same command, code, packages, data and upstream "
        r"runs",
        out[-1],
    )
    rec = pipeline.record("a")
    assert rec["step"] == "a" and rec["code"] == {"commit": "c1", "digest": "d1", "dirty": False}
    assert rec["inputs"]["argv"] == list(step.argv) and rec["seconds"] >= 0 and rec["resumed"] is False
    assert not (tmp / "results" / "a" / records.STARTED).exists()


def test_changed_command_reruns(root):
    tmp, _ = root
    pipeline.run_steps((fake(tmp, "a", "one"),))
    assert [d.reason for d in pipeline.plan((fake(tmp, "a", "two"),))] == ["its command changed"]
    pipeline.run_steps((fake(tmp, "a", "two"),))
    assert runs(tmp, "a") == 2
    assert (tmp / "results" / "a" / "seen.txt").read_text() == "two"  # the old folder was removed first


def test_changed_upstream_reruns_downstream(root):
    tmp, _ = root
    a, b, c = fake(tmp, "a"), fake(tmp, "b", reads=("a",)), fake(tmp, "c")
    pipeline.run_steps((a, b, c))
    a2 = fake(tmp, "a", "new")
    assert [(d.step.name, d.run, d.reason) for d in pipeline.plan((a2, b, c))] == [
        ("a", True, "its command changed"),
        ("b", True, "its upstream step a runs before it"),
        ("c", False, pipeline.plan((c,))[0].reason),
    ]
    pipeline.run_steps((a2, b, c))
    assert (runs(tmp, "a"), runs(tmp, "b"), runs(tmp, "c")) == (2, 2, 1)
    assert pipeline.record("b")["inputs"]["reads"] == {"a": pipeline.record("a")["run"]}
    pipeline.run_steps((a2,))  # reused: b's input is still a's run
    pipeline.run_steps((fake(tmp, "a", "newer"),))  # a alone runs again: b's record names a's old run
    assert pipeline.plan((b,))[0].reason == "its upstream step a was made again since"


def test_interrupted_step_reruns_afresh(root):
    tmp, _ = root
    step = fake(tmp, "a")
    pipeline.run_steps((step,))
    (tmp / "results" / "a" / records.RECORD).unlink()  # a folder without a record: killed before the end
    assert pipeline.plan((step,))[0].reason == "interrupted (its folder has no record)"
    pipeline.run_steps((step,))
    assert runs(tmp, "a") == 2 and (tmp / "results" / "a" / "seen.txt").read_text() == "a"


def test_failed_step_has_no_record_and_one_line_error(root):
    tmp, _ = root
    (tmp / "fail").touch()
    with pytest.raises(SystemExit) as e:
        pipeline.run_steps((fake(tmp, "a"), fake(tmp, "b")))
    msg = str(e.value)
    assert msg.startswith("mtpp: error: step 'a' failed (exit code 3") and "\n" not in msg
    assert pipeline.record("a") is None and runs(tmp, "b") == 0
    assert (tmp / "results" / "a" / records.STARTED).is_file()


def test_interrupted_resumable_step_resumes_with_same_inputs(root):
    tmp, code = root
    (tmp / "fail").touch()
    step = fake(tmp, "a", resumes=True)
    with pytest.raises(SystemExit):
        pipeline.run_steps((step,))
    (tmp / "fail").unlink()
    [d] = pipeline.plan((step,))
    assert d.resume and d.reason.startswith("interrupted; resumed with the same inputs")
    pipeline.run_steps((step,))
    assert (tmp / "results" / "a" / "seen.txt").read_text() == "aa"  # the folder was kept
    assert pipeline.record("a")["resumed"] is True
    # interrupted with other inputs (here the code): afresh
    (tmp / "fail").touch()
    with pytest.raises(SystemExit):
        pipeline.run_steps((step,), fresh=True)
    (tmp / "fail").unlink()
    code["digest"] = "d2"
    [d] = pipeline.plan((step,))
    assert (d.run, d.resume, d.reason) == (True, False, "interrupted (its folder has no record)")
    pipeline.run_steps((step,))
    assert (tmp / "results" / "a" / "seen.txt").read_text() == "a"


def test_code_change_reruns_and_made_with_names_one_commit(root):
    tmp, code = root
    steps = (fake(tmp, "a"), fake(tmp, "b", reads=("a",)))
    pipeline.run_steps(steps)
    assert pipeline.made_with(steps) == pipeline.Made(("c1",), "c1", True, False, ())
    code["digest"] = "d2"  # an uncommitted change of the code
    assert [d.reason for d in pipeline.plan(steps)] == [
        "the code changed (it was made at commit c1)",
        "its upstream step a runs before it",
    ]
    pipeline.run_steps(steps[:1])
    assert (runs(tmp, "a"), runs(tmp, "b")) == (2, 1)
    made = pipeline.made_with(steps)
    assert made == pipeline.Made(("c1",), "c1", False, True, ()) and made.commit == "c1"
    assert pipeline.record("a")["code"] == {"commit": "c1", "digest": "d2", "dirty": True}
    assert pipeline.made_with((*steps, fake(tmp, "c"))).missing == ("c",)


def test_docs_only_commit_reuses_and_names_head(root):
    tmp, code = root
    steps = (fake(tmp, "a"), fake(tmp, "b", reads=("a",)))
    pipeline.run_steps(steps)
    code["head"] = ("c2", "d1")  # a commit that changed no code: the steps stand, made with HEAD's code
    assert [d.run for d in pipeline.plan(steps)] == [False, False]
    made = pipeline.made_with(steps)
    assert made == pipeline.Made(("c1",), "c2", True, False, ()) and made.commit == "c2"


def test_fresh_reruns_everything(root):
    tmp, _ = root
    steps = (fake(tmp, "a"), fake(tmp, "b", reads=("a",)))
    pipeline.run_steps(steps)
    assert [d.reason for d in pipeline.plan(steps, fresh=True)] == ["fresh: every step runs again"] * 2
    pipeline.run_steps(steps, fresh=True)
    assert (runs(tmp, "a"), runs(tmp, "b")) == (2, 2)


def _step_on_scenes(tmp, content: bytes):
    """(a dataroot holding one scene file of `content`, a fake step reading it), the step run once."""
    data = tmp / "scenes"
    data.mkdir()
    (data / "s1.pkl").write_bytes(content)
    step = fake(tmp, "a", data=(str(data),))
    pipeline.run_steps((step,))
    return data, step


def test_changed_data_reruns(root):
    tmp, _ = root
    data, step = _step_on_scenes(tmp, b"1")
    pipeline.run_steps((step,))
    (data / "s2.pkl").write_bytes(b"2")
    assert pipeline.plan((step,))[0].reason == f"the data in {data} changed"
    pipeline.run_steps((step,))
    assert runs(tmp, "a") == 2


def test_a_recopied_dataroot_is_the_same_data_and_new_content_is_not(root):
    """The data digest reads content, not mtime: a dataroot copied afresh (new mtimes, as each session's shared
    folder is) reuses the step; one byte changed in a scene, same size, reruns it."""
    import os

    tmp, _ = root
    data, step = _step_on_scenes(tmp, b"12")
    os.utime(data / "s1.pkl", ns=(10**18, 10**18))
    assert not pipeline.plan((step,))[0].run
    (data / "s1.pkl").write_bytes(b"13")
    os.utime(data / "s1.pkl", ns=(10**18, 10**18))
    assert pipeline.plan((step,))[0].reason == f"the data in {data} changed"


def test_step_before_its_upstream_is_an_error(root):
    tmp, _ = root
    with pytest.raises(SystemExit, match=r"^mtpp: error: step 'b' reads step 'a', which comes after it$"):
        pipeline.plan((fake(tmp, "b", reads=("a",)), fake(tmp, "a")))


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_code_digest_ignores_docs(tmp_path):
    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t", *args], check=True)

    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "m.py").write_text("x = 1\n")
    (tmp_path / "README.md").write_text("docs\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-qm", "one")
    first = records.code_digest(tmp_path)
    commit, head = records.head_code(tmp_path)
    assert head == first and re.fullmatch(r"[0-9a-f]{12}", commit)
    (tmp_path / "README.md").write_text("more docs\n")
    git("commit", "-qam", "docs")
    assert records.code_digest(tmp_path) == records.head_code(tmp_path)[1] == first
    (tmp_path / "src" / "m.py").write_text("x = 2\n")  # dirty: the working tree differs from HEAD
    assert records.code_digest(tmp_path) != first and records.head_code(tmp_path)[1] == first
    (tmp_path / "src" / "m.py").write_text("x = 1\n")
    (tmp_path / "src" / "new.py").write_text("y = 1\n")  # a new file git does not ignore counts too
    assert records.code_digest(tmp_path) != first


def test_real_steps_declare_what_they_read():
    steps = (*results.STEPS, results.SWEEPS, results.TABLES)
    names = [st.name for st in steps]
    for st in steps:
        text = " ".join(st.argv)
        named = set(re.findall(rf"{re.escape(str(pipeline.ROOT))}/([\w-]+)", text)) - {st.name}
        named |= {m or "main" for m in pipeline.BEST.findall(text)}  # {best}: main's checkpoint, {best:S}: S's
        assert set(st.reads) == named, st.name
        assert all(names.index(r) < names.index(st.name) for r in st.reads), st.name
        assert st.data == ((results.REAL,) if results.REAL in text else ()), st.name
    assert [st.name for st in steps if st.resumes] == [
        "crossval-tpp-folds",
        "crossval",
        *(f"crossval-seed{s}" for s in (1, 2, 3, 4)),
        "crossval-ablations",
        "sweeps",
    ]


def test_threads_set_the_steps_environment_and_are_an_input(root):
    tmp, _ = root
    out = tmp / "results" / "t" / "threads.txt"
    code = f"import os, pathlib; p = pathlib.Path({str(out)!r}); p.parent.mkdir(parents=True, exist_ok=True); "
    code += "p.write_text(os.environ.get('OMP_NUM_THREADS', '-'))"
    step = pipeline.Step("t", ("python", "-c", code), hydra=False, threads=1)
    assert step.command().startswith("OMP_NUM_THREADS=1 python -c ")
    pipeline.run_steps((step,))
    assert out.read_text() == "1" and pipeline.record("t")["inputs"]["threads"] == 1
    two = pipeline.Step("t", step.argv, hydra=False, threads=2)
    assert pipeline.plan((two,))[0].reason == "its threads changed (it ran on 1)"


def test_a_step_reading_an_unfinished_step_outside_the_pass_is_refused(root):
    tmp, _ = root
    a, b = fake(tmp, "a"), fake(tmp, "b", reads=("a",))
    msg = r"^mtpp: error: step 'b' reads step 'a', which has no record: run 'a' first \(or in the same pass\)$"
    with pytest.raises(SystemExit, match=msg):
        pipeline.run_steps((b,))
    pipeline.run_steps((a,))
    pipeline.run_steps((b,))  # a lane that runs b alone, once a has finished
    assert (runs(tmp, "a"), runs(tmp, "b")) == (1, 1)


def test_a_step_another_pass_holds_is_refused_by_name(root):
    tmp, _ = root
    a, b = fake(tmp, "a"), fake(tmp, "b", reads=("a",))
    pipeline.run_steps((a,))
    held = pipeline.ROOT / ".running" / "a"
    hold = "import sys, time; from mtpp.rundir import lock; lock(sys.argv[1]); print('held', flush=True); "
    hold += "time.sleep(60)"
    other = subprocess.Popen([sys.executable, "-c", hold, str(held)], stdout=subprocess.PIPE, text=True)
    try:
        assert other.stdout.readline().strip() == "held"
        assert pipeline.plan((a,))[0].reason.startswith(f"running now in another pass (pid {other.pid})")
        with pytest.raises(SystemExit, match=rf"^mtpp: error: step 'a': .* in use by another run \(pid {other.pid}\)"):
            pipeline.run_steps((a,))
        running = rf"^mtpp: error: step 'b' reads step 'a', which pid {other.pid} is running now$"
        with pytest.raises(SystemExit, match=running):
            pipeline.run_steps((b,))
    finally:
        other.kill()
        other.wait()
    pipeline.run_steps((a, b))  # released: the same pass runs both, and a second pass after it reuses them
    pipeline.run_steps((a, b))
    assert (runs(tmp, "a"), runs(tmp, "b")) == (1, 1)


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_the_reports_rendering_code_counts_only_for_report_steps(tmp_path):
    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t", *args], check=True)

    report = tmp_path / "src" / "mtpp" / "report"
    report.mkdir(parents=True)
    for name in ("__init__.py", "text.py", "tables.py"):
        (report / name).write_text("x = 1\n")
    (tmp_path / "src" / "mtpp" / "fit.py").write_text("x = 1\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-qm", "one")
    sweeps = ("src/mtpp/report/build.py",)
    first = {r: records.code_digest(tmp_path, report=r) for r in (True, False, sweeps)}
    assert first[True] != first[False] and records.head_code(tmp_path, report=False)[1] == first[False]
    (report / "tables.py").write_text("x = 2\n")  # rendering only: the training steps stand
    assert records.code_digest(tmp_path, report=False) == first[False]
    assert records.code_digest(tmp_path, report=sweeps) == first[sweeps]
    assert records.code_digest(tmp_path, report=True) != first[True]
    (report / "build.py").write_text("x = 1\n")  # a new file of the report that a step names
    assert records.code_digest(tmp_path, report=sweeps) != first[sweeps]
    assert records.code_digest(tmp_path, report=False) == first[False]
    (report / "text.py").write_text("x = 2\n")  # imported by eval.py and fit.py: every step
    assert records.code_digest(tmp_path, report=False) != first[False]
    assert pipeline.Step("r", ("python", "-m", "mtpp.report.curves")).scope is True
    assert pipeline.Step("t", ("python", "train.py", "experiment=quick")).scope is False
    assert pipeline.Step("c", ("python", "-m", "mtpp.compare")).scope is False
    assert results.SWEEPS.scope == ("src/mtpp/report/build.py", "src/mtpp/report/runs.py")


def test_every_hydra_steps_overrides_parse():
    """A Hydra step's arguments are overrides in Hydra's grammar (a row label with `(` in a dict key once failed
    only after 3 h of upstream steps)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    hydra_steps = [st for st in results.STEPS if st.hydra]
    assert {"main", "compare-synthetic", "compare-real"} <= {st.name for st in hydra_steps}
    for st in hydra_steps:
        start = 3 if st.argv[1] == "-m" else 2  # python -m module ... | python script.py ...
        for token in st.argv[start:]:  # {best}, {best:S}: a checkpoint the pipeline fills in
            parser.parse_override(pipeline.BEST.sub("outputs/x.ckpt", token))  # raises on a bad input
    labels = [str(k) for k in parser.parse_override(_compare_arg()).value()]
    assert set(results.BUDGET_RUNS.values()) <= set(labels) and results.TPP_MAP_LABEL in labels


def _compare_arg() -> str:
    step = next(st for st in results.STEPS if st.name == "compare-synthetic")
    return next(t for t in step.argv if t.startswith("predictions="))
