"""Imports go one way: library modules beneath thin commands, no cycle, deferred imports only where listed.

The graph is built from the source with ``ast`` (nothing is imported), every ``import`` counted,
those inside functions included. The rules (docs/MODEL.md, "Layers"):

- a **command** is a ``__main__.py`` file or a module that calls its ``main()`` under a top-level
  ``if __name__ == "__main__":``. A package's ``__init__.py`` is never one (``python -m pkg`` runs
  ``pkg/__main__.py``), so importing ``h3o.data.synthetic`` is importing its library;
- no module of h3o imports a command (commands included: two commands share code through a
  library module);
- the import graph has no cycle;
- a command may import its library inside its functions, once its arguments are parsed, so that ``--help``
  and a wrong flag answer without loading torch or Lightning (``tests/test_cli_imports.py`` runs them);
- in a library module, an import inside a function is allowed only where listed in ``DEFERRED`` below,
  each to keep a heavy dependency out of the modules that do not need it, and each with a
  ``# deferred: <why>`` comment on its own line or above the run of imports it belongs to.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "h3o"

COMMANDS = {
    "h3o.bench.__main__", "h3o.bench.gpu_check", "h3o.bench.ort_session", "h3o.bench.worker", "h3o.data.nuscenes.__main__", "h3o.data.semantickitti",
    "h3o.data.synthetic.__main__", "h3o.diagnostics", "h3o.evaluate", "h3o.export", "h3o.fit", "h3o.predict",
    "h3o.label_efficiency", "h3o.notebooks", "h3o.oracle", "h3o.publish", "h3o.sweep", "h3o.view", "h3o.viz.viewer_shot",
}
"""The command modules (``python -m <module>``); each parses arguments and calls library modules."""

DEFERRED = {
    ("h3o.model.sampling", "scipy.sparse"): "scipy, only for the CPU backward of the stencil sampler",
    ("h3o.bench.measure", "h3o.eval.loading"): "Lightning, only in a bench worker that reads a checkpoint",
    ("h3o.bench.measure", "h3o.lit.module"): "Lightning, only in the workers of the training-step jobs",
    ("h3o.bench.markdown", "matplotlib"): "only for --plot",
    ("h3o.bench.markdown", "matplotlib.pyplot"): "only for --plot (after matplotlib.use('Agg'))",
    ("h3o.data.colours", "matplotlib"): "only to draw (the label specs that data workers load use none of it)",
    ("h3o.data.colours", "matplotlib.colors"): "only to draw a scalar map",
    ("h3o.eval.onnx", "onnxruntime"): "optional, only to check an exported file",
    ("h3o.eval.validate", "h3o.viz.model_figures"): "matplotlib, only for evaluate --viz",
    ("h3o.viz.curves", "matplotlib"): "only to draw",
    ("h3o.viz.curves", "matplotlib.pyplot"): "only to draw (after matplotlib.use('Agg'))",
    ("h3o.train.compile", "torch._dynamo"): "the compiler stack, only when trainer.compile names a stage",
    ("h3o.config.cli", "h3o.config.load"): "torch and Lightning, only once a command's arguments are parsed",
    ("h3o.config.cli", "h3o.config.schema"): "torch and Lightning, only once a command's arguments are parsed",
    ("h3o.config.cli", "h3o.core.hardware"): "torch, only once a command's arguments are parsed",
    ("h3o.config.cli", "h3o.core.structured"): "omegaconf, only once a command's arguments are parsed",
    ("h3o.config.cli", "h3o.data.prepared"): "torch, only once a command's arguments are parsed",
    ("h3o.config.cli", "torch"): "only once a command's arguments are parsed",
    ("h3o.bench.options", "torch"): "only once the bench's arguments are parsed",
    ("h3o.sweeps.cluster", "submitit"): "optional (the cluster extra), only for executor: submitit",
}
"""(module, imported module) -> why the import waits until a function runs."""

LAYERS = ["core", "data", "metrics", "model", "viz", "lit", "config", "eval", "train", "sweeps", "bench"]
"""The layer folders of h3o, lowest first (docs/MODEL.md, "Layers", lists them in this order); the
commands sit at the top level, above every layer. A library module imports only from its own layer
and the layers below it."""

MODEL_MD = Path(__file__).resolve().parent.parent / "docs" / "MODEL.md"


def layer_of(module: str) -> int:
    """The index of a module's layer in ``LAYERS``; ``len(LAYERS)`` for the top-level modules (the commands)."""
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 2 or (len(parts) == 2 and parts[1] in LAYERS) else len(LAYERS)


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


def _import_lines(path: Path) -> set[int]:
    """The lines (1-based) that the import statements of a file span."""
    nodes = [n for n in ast.walk(ast.parse(path.read_text(), str(path))) if isinstance(n, (ast.Import, ast.ImportFrom))]
    return {i for n in nodes for i in range(n.lineno, n.end_lineno + 1)}


def _comment_above(lines: list[str], line: int, import_lines: set[int]) -> str:
    """The line above the run of import lines that holds ``line`` (1-based), or '' at the top of the file."""
    above = line - 1
    while above in import_lines or (above >= 1 and not lines[above - 1].strip() and above - 1 in import_lines):
        above -= 1
    return lines[above - 1] if above >= 1 else ""


def test_function_level_imports_are_only_the_listed_deferrals():
    mods = _modules()
    found, uncommented = set(), []
    for m, f in mods.items():
        if m in COMMANDS:
            continue
        lines, import_lines = f.read_text().splitlines(), _import_lines(f)
        for name, module, in_function, line in _imports(m, f):
            if not in_function:
                continue
            found.add((m, _resolve(name, mods) or module))
            if "# deferred:" not in lines[line - 1] and "# deferred:" not in _comment_above(lines, line, import_lines):
                uncommented.append(f"{f.name}:{line}")
    assert found == set(DEFERRED), f"unlisted: {sorted(found - set(DEFERRED))}; listed but gone: {sorted(set(DEFERRED) - found)}"
    assert uncommented == [], f"deferred imports without a '# deferred: <why>' comment: {uncommented}"


def test_every_module_sits_in_a_layer_folder_or_is_a_top_level_command():
    mods = _modules()
    folders = {m.split(".")[1] for m in mods if m.count(".") >= 2 or (m.count(".") == 1 and (PACKAGE / m.split(".")[1]).is_dir())}
    assert folders == set(LAYERS), f"folders of h3o that are not layers: {sorted(folders - set(LAYERS))}; layers without a folder: {sorted(set(LAYERS) - folders)}"
    top = sorted(m for m in mods if layer_of(m) == len(LAYERS) and m != "h3o")
    assert [m for m in top if m not in COMMANDS] == [], "the top level of h3o holds only commands"


def test_library_modules_import_only_their_layer_and_the_layers_below():
    up = sorted(f"{m} -> {t}" for m, targets in graph().items() if m not in COMMANDS
                for t in targets if layer_of(t) > layer_of(m))
    assert up == [], "upward imports: " + ", ".join(up)


def test_layer_rule_on_known_names():
    assert layer_of("h3o.core.geometry") == 0 and layer_of("h3o.data.nuscenes.tables") == 1
    assert layer_of("h3o.bench") == LAYERS.index("bench") and layer_of("h3o.fit") == len(LAYERS) == layer_of("h3o")


def test_the_layer_table_of_model_md_lists_the_folders_in_order():
    text = MODEL_MD.read_text()
    section = text.split("\n## Layers\n", 1)[1].split("\n## ", 1)[0]
    table = section.split("\n| folder |", 1)[1].split("\n\n", 1)[0]  # the first table of the section
    rows = [line for line in table.splitlines() if line.startswith("| `")]
    listed = [row.split("|")[1].strip().strip("`").rstrip("/") for row in rows]
    assert listed == LAYERS + ["h3o"], f"docs/MODEL.md's layer table lists {listed}"
