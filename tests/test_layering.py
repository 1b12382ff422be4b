"""The import graph of src/trailmap (every import statement, those inside functions and under
``TYPE_CHECKING`` included, read from the AST): no cycle between modules, no import upward
across the layers, no stage package importing another, the pipeline package in small
modules, and no private name used outside the module that owns it.

Layers, low to high (a module imports only its own package and lower layers)::

    base   trailmap (the package root), errors, types, classes, geometry, fileio, configfile,
           runtime, records, robot, kernels
    io     reading and writing logs, map files
    sim    the simulator: makes recordings and their ground truth from io and base
    stages perception, terrain, mapping, planning, evaluation: typed values in and out, none
           imports another; evaluation judges against the simulator's ground truth records
           (``trailmap.sim.truth``) and finds recordings' truth through its own interface
           (``trailmap.evaluation.ground_truth``), which the simulator provides
    config composes the stages' parameter models (their ``params`` modules only)
    pipeline
    cli

An import of a package's submodule counts as an edge to that submodule only (not to the
parent package's ``__init__``, which Python also runs).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "trailmap"

BASE = ("trailmap", "errors", "types", "classes", "geometry", "fileio", "configfile",
        "runtime", "records", "robot", "resources", "settings", "kernels")  # fmt: skip
STAGES = ("perception", "terrain", "mapping", "planning", "evaluation")
LAYER = {**dict.fromkeys(BASE, 0), "io": 1, "sim": 2, **dict.fromkeys(STAGES, 3),
         "config": 4, "pipeline": 5, "cli": 6}  # fmt: skip

# Import cycles accepted for now (none): a new cycle fails the test, and so does a listed one
# that is gone.
KNOWN_CYCLES: list[set[str]] = []


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _graph() -> dict[str, dict[str, int]]:
    """module -> {imported trailmap module: line of the first such import}."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, dict[str, int]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        out: dict[str, int] = {}
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    module = ".".join(base + ([node.module] if node.module else []))
                else:
                    module = node.module or ""
                # `from pkg import sub` imports the submodule when there is one
                targets = [f"{module}.{a.name}" if f"{module}.{a.name}" in modules else module
                           for a in node.names]
            for t in targets:
                if t.split(".")[0] == "trailmap" and t in modules and t != name:
                    out.setdefault(t, node.lineno)
        graph[name] = out
    return graph


GRAPH = _graph()


def _package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "trailmap"


def _cycles(graph: dict[str, dict[str, int]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_every_package_has_a_layer():
    packages = {_package(m) for m in GRAPH}
    assert packages <= set(LAYER), f"give these a layer: {sorted(packages - set(LAYER))}"


def test_no_import_cycle():
    cycles = _cycles(GRAPH)
    assert [c for c in cycles if c not in KNOWN_CYCLES] == [], cycles
    assert [c for c in KNOWN_CYCLES if c not in cycles] == [], (
        "a known cycle is gone: remove it from KNOWN_CYCLES")


def _violations() -> list[str]:
    bad = []
    for module, imports in sorted(GRAPH.items()):
        src = _package(module)
        for target, line in sorted(imports.items()):
            dst = _package(target)
            if src == dst:
                continue
            where = f"{module}:{line} imports {target}"
            if LAYER[dst] > LAYER[src]:
                bad.append(f"{where} (upward: {src} -> {dst})")
            elif LAYER[dst] == LAYER[src] and src in STAGES:
                bad.append(f"{where} (one stage package reaching into another)")
            elif src == "config" and dst in STAGES and not target.endswith(".params"):
                bad.append(f"{where} (config composes the stages' params modules only)")
    return bad


def test_no_upward_or_stage_to_stage_import():
    bad = _violations()
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("rule", ["upward", "stage"])
def test_the_rules_can_fail(rule, monkeypatch):
    """An upward import and a stage-to-stage import are caught."""
    extra = ({"trailmap.io.reader": {"trailmap.pipeline.cache": 1}} if rule == "upward"
             else {"trailmap.terrain.stage": {"trailmap.mapping.registration": 1}})
    for module, imports in extra.items():
        monkeypatch.setitem(GRAPH, module, {**GRAPH[module], **imports})
    assert any(("upward" if rule == "upward" else "another") in v for v in _violations())


def test_a_cycle_is_found():
    graph = {"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"a": 1}}
    assert _cycles(graph) == [{"a", "b", "c"}]


def test_the_pipeline_is_in_small_modules():
    """No module of trailmap.pipeline over 600 lines and no class there over 300."""
    big = []
    for path in sorted((PACKAGE / "pipeline").rglob("*.py")):
        text = path.read_text()
        if text.count("\n") > 600:
            big.append(f"{path.name}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ClassDef) and node.end_lineno - node.lineno > 300:
                big.append(f"{path.name}: class {node.name} "
                           f"{node.end_lineno - node.lineno} lines")
    assert not big, big


# Private attributes of third-party objects that trailmap reads (torch's module table and
# batch-norm base class, os._exit).
LIBRARY_PRIVATE = {"_modules", "_BatchNorm", "_exit"}


def _private_uses(module: str, path: Path) -> list[str]:
    """Private names this module takes from another: ``from x import _name``, and ``obj._name``
    (``obj`` not ``self``/``cls``) where the module itself defines no ``_name``."""
    tree = ast.parse(path.read_text(), str(path))
    own = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            own.add(node.name)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            own.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            own.add(node.id)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            own.add(node.target.id)
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            for a in node.names:
                if a.name.startswith("_") and not a.name.startswith("__"):
                    bad.append(f"{module}:{node.lineno} imports {a.name}")
        elif (isinstance(node, ast.Attribute) and node.attr.startswith("_")
              and not node.attr.startswith("__") and node.attr not in own
              and node.attr not in LIBRARY_PRIVATE
              and not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"))):
            bad.append(f"{module}:{node.lineno} uses {ast.unparse(node)}")
    return bad


def test_no_private_name_crosses_modules():
    """A name another module uses has a public form in its owning module."""
    bad = [b for p in sorted(PACKAGE.rglob("*.py")) for b in _private_uses(_module_name(p), p)]
    assert not bad, "\n".join(bad)


def test_the_private_name_rule_can_fail(tmp_path):
    path = tmp_path / "m.py"
    path.write_text("from trailmap.io.x import _hidden\n\ndef f(reader):\n"
                    "    return reader._check(1)\n")
    assert len(_private_uses("m", path)) == 2
