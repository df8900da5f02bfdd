"""Imports go one way: library modules beneath thin commands, no cycle, deferred imports only where listed.

The graph is built from the source with ``ast`` (nothing is imported), every ``import`` counted,
those inside functions included. The rules (docs/MODEL.md, "Layers"):

- a **command** is a ``__main__.py`` file or a module that calls its ``main()`` under a top-level
  ``if __name__ == "__main__":``. A package's ``__init__.py`` is never one (``python -m pkg`` runs
  ``pkg/__main__.py``), so importing ``h3o.data.synthetic`` is importing its library;
- no module of h3o imports a command (commands included: two commands share code through a
  library module);
- the import graph has no cycle;
- an import inside a function is allowed only where listed in ``DEFERRED`` below, each to keep a heavy
  dependency out of the modules that do not need it, and each with a ``# deferred: <why>`` comment
  on the line above it or on its own line.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "h3o"

COMMANDS = {
    "h3o.bench.__main__", "h3o.bench.gpu_check", "h3o.bench.ort_session", "h3o.bench.worker", "h3o.data.nuscenes", "h3o.data.semantickitti",
    "h3o.data.synthetic.__main__", "h3o.diagnostics", "h3o.evaluate", "h3o.export", "h3o.fit", "h3o.predict",
    "h3o.label_efficiency", "h3o.sweep", "h3o.view",
}
"""The command modules (``python -m <module>``); each parses arguments and calls library modules."""

DEFERRED = {
    ("h3o.model.render", "scipy.sparse"): "scipy, only for the CPU backward of the stencil sampler",
    ("h3o.bench.measure", "h3o.inference"): "Lightning, only in a bench worker that reads a checkpoint",
    ("h3o.bench.measure", "h3o.lit"): "Lightning, only in the workers of the training-step jobs",
    ("h3o.bench.report", "matplotlib"): "only for --plot",
    ("h3o.bench.report", "matplotlib.pyplot"): "only for --plot (after matplotlib.use('Agg'))",
    ("h3o.data.colours", "matplotlib"): "only to draw (the label specs that data workers load use none of it)",
    ("h3o.data.colours", "matplotlib.colors"): "only to draw a scalar map",
    ("h3o.deploy", "onnxruntime"): "optional, only to check an exported file",
    ("h3o.evaluation", "h3o.pictures"): "matplotlib, only for evaluate --viz",
    ("h3o.label_efficiency", "matplotlib"): "only to draw",
    ("h3o.label_efficiency", "matplotlib.pyplot"): "only to draw (after matplotlib.use('Agg'))",
}
"""(module, imported module) -> why the import waits until a function runs."""


def _modules() -> dict[str, Path]:
    mods = {}
    for f in sorted(PACKAGE.rglob("*.py")):
        parts = list(f.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = f
    return mods


def _imports(name: str, path: Path) -> list[tuple[str, str, bool, int]]:
    """(absolute imported name, its module, inside a function, line) of every import statement of a
    module; ``from X import a`` gives ``("X.a", "X", ...)`` (``X.a`` a submodule or a name in X)."""
    tree = ast.parse(path.read_text(), str(path))
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                out.extend((a.name, a.name, in_function, child.lineno) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    anchor = package[: len(package) - child.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                out.extend((f"{base}.{a.name}", base, in_function, child.lineno) for a in child.names)
            visit(child, in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(tree, False)
    return out


def _resolve(imported: str, mods: dict[str, Path]) -> str | None:
    """The h3o module an imported name lives in (the longest module prefix), or None outside h3o."""
    while imported and imported not in mods:
        imported = imported.rpartition(".")[0]
    return imported or None


def _is_command(path: Path) -> bool:
    if path.name == "__main__.py":
        return True
    if path.name == "__init__.py":
        return False
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.If) and isinstance(node.test, ast.Compare) and isinstance(node.test.left, ast.Name) \
                and node.test.left.id == "__name__":
            return True
    return False


def graph() -> dict[str, set[str]]:
    """module -> the h3o modules it imports (at any level, functions included)."""
    mods = _modules()
    edges = {}
    for m, f in mods.items():
        targets = {_resolve(name, mods) for name, _, _, _ in _imports(m, f)}
        edges[m] = {t for t in targets if t is not None and t != m}
    return edges


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            connect(v)
    return out


def test_cycle_finder_on_a_known_graph():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a", "e"}, "e": {"d"}, "f": set()}
    assert sorted(cycles(g)) == [["a", "b", "c"], ["d", "e"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_relative_and_function_level_imports_are_seen(tmp_path):
    pkg = tmp_path / "h3o" / "sub"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("from .b import x\n")
    (pkg / "a.py").write_text("import os\n\ndef f():\n    from . import b\n    from ..top import y\n")
    assert _imports("h3o.sub", pkg / "__init__.py") == [("h3o.sub.b.x", "h3o.sub.b", False, 1)]
    assert _imports("h3o.sub.a", pkg / "a.py") == [
        ("os", "os", False, 1), ("h3o.sub.b", "h3o.sub", True, 4), ("h3o.top.y", "h3o.top", True, 5)]
    (pkg / "cmd.py").write_text('def main():\n    pass\n\n\nif __name__ == "__main__":\n    main()\n')
    assert _is_command(pkg / "cmd.py") and not _is_command(pkg / "a.py") and not _is_command(pkg / "__init__.py")


def test_commands_are_the_known_ones():
    """A new command joins COMMANDS (and the map in docs/MODEL.md)."""
    assert {m for m, f in _modules().items() if _is_command(f)} == COMMANDS


def test_no_import_cycle():
    assert cycles(graph()) == []


def test_no_module_imports_a_command():
    bad = sorted(f"{m} -> {t}" for m, targets in graph().items() for t in targets if t in COMMANDS)
    assert bad == [], "library code belongs in a library module that the command imports: " + ", ".join(bad)


def test_function_level_imports_are_only_the_listed_deferrals():
    mods = _modules()
    found, uncommented = set(), []
    for m, f in mods.items():
        lines = f.read_text().splitlines()
        for name, module, in_function, line in _imports(m, f):
            if not in_function:
                continue
            found.add((m, _resolve(name, mods) or module))
            if "# deferred:" not in lines[line - 1] and "# deferred:" not in lines[line - 2]:
                uncommented.append(f"{f.name}:{line}")
    assert found == set(DEFERRED), f"unlisted: {sorted(found - set(DEFERRED))}; listed but gone: {sorted(set(DEFERRED) - found)}"
    assert uncommented == [], f"deferred imports without a '# deferred: <why>' comment: {uncommented}"
