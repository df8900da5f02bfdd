"""A run folder ``out_dir/name``: where it is, the code version its results came from, and the clean-up a
resume needs.

- ``code_version``: a fingerprint of the h3o sources a run trained with (in its ``results.json``), so
  a sweep can tell a result trained on other code from a current one.
- ``drop_untracked_best``: best-*.ckpt files a resumed checkpoint does not know are removed.
"""

from __future__ import annotations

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
