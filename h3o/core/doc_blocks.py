"""Generated blocks in the docs: a command that measures something writes its table between the markers
``<!-- <kind>:<name> begin -->`` and ``<!-- <kind>:<name> end -->`` of a page of docs/ (README.md holds only
short ones), and a test reads the block back against the file it says it comes from."""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path

from h3o.core.io import atomic_write_text


def markers(name: str, kind: str = "sweep") -> tuple[str, str]:
    return f"<!-- {kind}:{name} begin -->", f"<!-- {kind}:{name} end -->"


def replace_block(text: str, name: str, block: str, kind: str = "sweep") -> str:
    """``text`` with every block between ``name``'s markers replaced by ``block``."""
    begin, end = markers(name, kind)
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    return pattern.sub(lambda _: f"{begin}\n{block}\n{end}", text)


def blocks_in(text: str, name: str, kind: str = "sweep") -> list[str]:
    """The contents of every block between ``name``'s markers (without the marker lines)."""
    begin, end = markers(name, kind)
    return [m.strip("\n") for m in re.findall(re.escape(begin) + r"(.*?)" + re.escape(end), text, re.S)]


def rewrite_blocks(repo: Path, targets, name: str, kind: str, source: Path, block: Callable[[str], str]) -> tuple[list[Path], list[Path]]:
    """Rewrite ``name``'s blocks in each of ``targets`` (files under ``repo``; a missing one is skipped) with
    ``block(link)``, where ``link`` is ``source`` (a path under ``repo``) as the target file links to it.
    Returns (the files rewritten, the files that hold the block)."""
    written, holding = [], []
    for t in targets:
        path = Path(repo) / t
        if not path.is_file():
            continue
        old = path.read_text()
        if markers(name, kind)[0] not in old:
            continue
        holding.append(path)
        link = Path(os.path.relpath(Path(repo) / source, path.parent)).as_posix()
        new = replace_block(old, name, block(link), kind)
        if new != old:
            atomic_write_text(path, new)
            written.append(path)
    return written, holding
