"""Atomic, deterministic file writing: a crash never leaves a half-written file behind."""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

_FIXED_DATE = (1980, 1, 1, 0, 0, 0)


def make_dir(path: str | os.PathLike) -> Path:
    """Create the folder ``path`` and its parents if missing; returns it as a Path. Where a component is a
    link to something that does not exist (``mkdir`` then fails with a bare 'File exists'), raises
    FileNotFoundError naming the link and its target; where one is a file, NotADirectoryError naming it."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as e:
        for p in (path, *path.parents):
            if p.is_symlink() and not p.exists():
                raise FileNotFoundError(f"{path}: cannot create this folder, {p} is a link to {os.readlink(p)}, "
                                        "which does not exist (create the target or remove the link)") from e
            if p.exists() and not p.is_dir():
                raise NotADirectoryError(f"{path}: cannot create this folder, {p} is a file") from e
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and an atomic rename."""
    path = Path(path)
    make_dir(path.parent)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True) + "\n")


def npz_bytes(compress: bool = True, **arrays: np.ndarray) -> bytes:
    """An .npz archive as bytes, byte-identical for identical arrays (fixed zip timestamps).

    ``np.savez`` stamps each member with the current time, so two runs differ; this does not.
    """
    buf = io.BytesIO()
    mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, "w", compression=mode) as zf:
        for name in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_FIXED_DATE)
            info.compress_type = mode
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def save_npz_atomic(path: str | os.PathLike, compress: bool = True, **arrays: np.ndarray) -> None:
    """Deterministic, atomic ``np.savez_compressed``."""
    atomic_write_bytes(path, npz_bytes(compress=compress, **arrays))


def load_npz(path: str | os.PathLike, keys: list[str], what: str = "") -> dict[str, np.ndarray]:
    """Load the named arrays of an .npz file; errors name the file and the missing key."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what}missing file {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise KeyError(f"{what}{path}: missing array(s) {missing}; has {z.files}")
            return {k: z[k] for k in keys}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise ValueError(f"{what}{path}: corrupt or unreadable npz ({e})") from e
