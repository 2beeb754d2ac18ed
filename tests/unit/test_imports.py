"""The import graph of src/mtpp, read with `ast` (imports inside functions count too): no import circle, the
sources and the world generator import nothing of mtpp.data, the model imports no source and no devkit, and
mtpp.data reads only the Source protocol (mtpp.domain), never an adapter."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[2] / "src"


def module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted((SRC / "mtpp").rglob("*.py"))}


def imported_names(name: str) -> set[str]:
    """Every dotted name module `name` imports (absolute; `from a import b` gives a and a.b)."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the package, `level - 1` packages up
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            out.add(module)
            out |= {f"{module}.{a.name}" for a in node.names}
    return out


def mtpp_module(dotted: str) -> str | None:
    """The module of ours that a dotted import name loads (`mtpp.world.X` -> mtpp.world), or None."""
    while dotted and dotted not in MODULES:
        dotted = dotted.rpartition(".")[0]
    return dotted or None


def edges(name: str) -> set[str]:
    """Our modules that `name` imports directly, anywhere in it."""
    found = {mtpp_module(d) for d in imported_names(name) if d == "mtpp" or d.startswith("mtpp.")}
    return {m for m in found if m is not None and m != name}


GRAPH = {name: edges(name) for name in MODULES}


def circles() -> set[tuple[str, ...]]:
    """Every import circle: the strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: set[tuple[str, ...]] = set()

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(GRAPH[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.add(tuple(sorted(component)))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    return out


def loaded(name: str) -> set[str]:
    """Every module of ours that `name` imports, directly or through others (anywhere in them)."""
    seen: set[str] = set()
    todo = [name]
    while todo:
        v = todo.pop()
        for w in GRAPH[v]:
            if w not in seen:
                seen.add(w)
                todo.append(w)
    return seen - {name}


def under(*packages: str) -> list[str]:
    return [m for m in MODULES if any(m == p or m.startswith(p + ".") for p in packages)]


SOURCES = set(under("mtpp.sources", "mtpp.world"))  # the adapters and the world generator


def test_the_walk_sees_the_package():
    assert {"mtpp.domain", "mtpp.world", "mtpp.world.writer", "mtpp.data.lane_index"} <= set(MODULES)
    assert "mtpp.domain" in GRAPH["mtpp.sources.nusc"] and "mtpp.world" in GRAPH["mtpp.sources.synthetic"]
    assert "mtpp.world" in GRAPH["mtpp.config_checks"]  # an import inside a function counts


def test_no_import_circle():
    found = sorted(circles())
    assert not found, "import circles: " + "; ".join(" <-> ".join(c) for c in found)


def test_the_training_core_knows_no_stage():
    """mtpp.fit fits one config; the pre-training and init_from are resolved above it (mtpp.stages), and the
    Hydra entry point (mtpp.train) is above both."""
    assert "mtpp.stages" not in loaded("mtpp.fit") and "mtpp.train" not in loaded("mtpp.fit")
    assert "mtpp.fit" in GRAPH["mtpp.stages"] and "mtpp.stages" in GRAPH["mtpp.train"]


def test_sources_and_world_import_nothing_of_data():
    for name in under("mtpp.sources", "mtpp.world"):
        wrong = sorted(m for m in loaded(name) if m == "mtpp.data" or m.startswith("mtpp.data."))
        assert not wrong, f"{name} imports {wrong} (directly or through others): only mtpp.domain and non-data modules"


def test_models_import_no_source_and_no_devkit():
    for name in under("mtpp.models"):
        wrong = sorted(d for d in imported_names(name) if d.split(".")[0] == "nuscenes" or mtpp_module(d) in SOURCES)
        assert not wrong, f"{name} imports {wrong}: the model knows no source, no world and no devkit"


def test_data_imports_no_source_but_the_protocol():
    """Sources produce Scenes (mtpp.domain); mtpp.data reads only the Source protocol there, never an adapter."""
    for name in under("mtpp.data"):
        wrong = sorted(GRAPH[name] & SOURCES)
        assert not wrong, f"{name} imports {wrong}"


RESIDUAL_NAMES = (
    "OffsetScale",
    "OffsetRidge",
    "ridge_weights",
    "fit_offset_ridge",
    "CVResidual",
    "least_squares_factors",
    "fit_offset_scale",
    "cv_path",
    "upgrade_state_dict",
)


def test_the_cv_residual_head_has_one_home():
    """Every CV-residual name is defined in mtpp.models.residual only, and MTPPNet.forward reads like the paper
    (at most 30 lines, one call into the head for positions)."""
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text())
        defined = {n.name for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
        if name != "mtpp.models.residual":
            assert not defined & set(RESIDUAL_NAMES), (name, sorted(defined & set(RESIDUAL_NAMES)))
    tree = ast.parse(MODULES["mtpp.models.network"].read_text())
    forward = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == "forward")
    assert forward.end_lineno - forward.lineno + 1 <= 30
    calls = [ast.unparse(n.func) for n in ast.walk(forward) if isinstance(n, ast.Call)]
    assert calls.count("self.residual.to_positions") == 1


def test_the_network_loads_old_checkpoints_on_old_torch_too():
    """The head's state-dict upgrade is registered through the hook API torch has had since 1.10 (the public
    `register_load_state_dict_pre_hook` needs torch 2.5, and pyproject allows torch >= 2.1)."""
    text = MODULES["mtpp.models.network"].read_text()
    assert "_register_load_state_dict_pre_hook(upgrade_state_dict, with_module=True)" in text


def test_only_the_report_loads_its_rendering_code():
    """Outside mtpp.report, no module loads a report module but the shared ones (records.SHARED): the code digest of
    the steps that run no report module (mtpp.report.records.in_scope) leaves the rest of the report out."""
    from mtpp.report import records

    shared = {module_name(SRC.parent / p) for p in records.SHARED}
    assert shared == {"mtpp.report", "mtpp.report.text"}
    for name in MODULES:
        if name == "mtpp.report" or name.startswith("mtpp.report."):
            continue
        report = {m for m in loaded(name) if m == "mtpp.report" or m.startswith("mtpp.report.")}
        assert report <= shared, (name, sorted(report - shared))
