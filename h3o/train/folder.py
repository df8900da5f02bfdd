"""A run folder ``out_dir/name``: where it is, the code version its results came from, and the clean-up a
resume needs.

- ``code_version``: a fingerprint of the h3o sources a run trained with (in its ``results.json``), so
  a sweep can tell a result trained on other code from a current one.
- ``training_code``: the same over only the sources the training path imports (``training_sources``), so a
  change to the viewer or a command leaves it as it was and two runs it names alike trained by the same code.
- ``drop_untracked_best``: best-*.ckpt files a resumed checkpoint does not know are removed.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import os
from pathlib import Path

from h3o.config.schema import Config


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """12 hex digits of the SHA-256 of the h3o package's Python sources (their paths and contents):
    it changes with any code change and with nothing else (docs, configs, git history)."""
    root = Path(__file__).resolve().parent.parent  # the h3o package
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:12]


TRAINING_ENTRY = "h3o.train.run"
"""The module whose ``fit`` every training goes through (``python -m h3o.fit``, the sweeps)."""


def _module_file(root: Path, name: str) -> Path | None:
    """The source file of the h3o module ``name`` (``h3o.a.b``) under ``root`` (the h3o package), or None."""
    parts = name.split(".")[1:]
    for f in (root.joinpath(*parts).with_suffix(".py") if parts else None, root.joinpath(*parts, "__init__.py")):
        if f is not None and f.is_file():
            return f
    return None


def _imported_modules(tree: ast.AST, module: str, is_package: bool) -> set[str]:
    """The h3o module names a module's syntax tree imports anywhere (at its top or inside a function): each
    ``import h3o.x``, ``from h3o.x import y`` (``h3o.x`` and ``h3o.x.y``, which may be a submodule) and
    relative ``from . import y``."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name == "h3o" or a.name.startswith("h3o.")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")[: len(module.split(".")) - node.level + (1 if is_package else 0)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if name == "h3o" or name.startswith("h3o."):
                out.add(name)
                out |= {f"{name}.{a.name}" for a in node.names}
    return out


def training_sources(root: Path | None = None, entry: str = TRAINING_ENTRY) -> list[Path]:
    """The h3o source files of the training path, sorted: ``entry``'s module and every h3o module it imports,
    directly or through others, at module level or inside a function, with the ``__init__.py`` of each package
    on the way. Read from the sources' import statements (nothing is imported), so it is the same on every
    machine. ``root``: the h3o package folder (default: the installed one)."""
    root = Path(root) if root is not None else Path(__file__).resolve().parent.parent
    seen: dict[str, Path] = {}
    todo = [entry]
    while todo:
        name = todo.pop()
        parts = name.split(".")
        for k in range(1, len(parts) + 1):  # a module's packages run their __init__ first
            prefix = ".".join(parts[:k])
            if prefix in seen:
                continue
            f = _module_file(root, prefix)
            if f is None:
                continue  # ``from h3o.x import name``: a name, not a module
            seen[prefix] = f
            todo += sorted(_imported_modules(ast.parse(f.read_bytes()), prefix, f.name == "__init__.py"))
    return sorted(set(seen.values()))


@functools.lru_cache(maxsize=1)
def training_code() -> str:
    """12 hex digits of the SHA-256 of ``training_sources`` (their paths under h3o/ and contents): it changes
    with the code a run trains and evaluates with, not with the rest of the package."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for f in training_sources(root):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:12]


def run_dir_of(cfg: Config) -> Path:
    """The run folder ``out_dir/name``."""
    return Path(cfg.out_dir) / cfg.name


def drop_untracked_best(ck: dict, ckpt_dir: Path) -> None:
    """Remove the best-*.ckpt files that the resumed checkpoint does not know: they were written after
    it (before a kill), the resume redoes that work, and the best callback would otherwise save its
    own copy beside them (``best-...-v1.ckpt``)."""
    if int(os.environ.get("LOCAL_RANK", "0")) != 0 or int(os.environ.get("NODE_RANK", "0")) != 0:
        return
    known = set()
    for key, state in (ck.get("callbacks") or {}).items():
        if "val/miou" in str(key) and isinstance(state, dict):
            known |= {Path(p).name for p in (state.get("best_k_models") or {})}
            known.add(Path(str(state.get("best_model_path") or "")).name)
    for p in ckpt_dir.glob("best-*.ckpt"):
        if p.name not in known:
            p.unlink(missing_ok=True)
