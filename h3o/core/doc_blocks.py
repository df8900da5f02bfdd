"""Generated blocks in the docs: a command that measures something writes its table between the markers
``<!-- <kind>:<name> begin -->`` and ``<!-- <kind>:<name> end -->`` of README.md or a page of docs/, and
a test reads the block back against the file it says it comes from."""

from __future__ import annotations

import re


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
