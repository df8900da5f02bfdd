"""Converter machinery shared by the dataset converters.

``run_conversion`` drives a per-sample function over all sample tokens with a progress bar, skips
samples already complete (resumable: a sample is complete once its ``sample.json`` exists, written
last and atomically), optionally uses worker processes, and returns a ``Summary``. Without
``skip_bad`` the first bad sample stops the run; everything already written stays valid.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import sys
import traceback
from collections import Counter
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from h3o.core.io import atomic_write_json
from h3o.data.prepared import is_sample_complete, write_split

log = logging.getLogger("h3o.data")


class SampleError(Exception):
    """A bad input for one sample; the message names the file and the sample token."""


class ConversionError(RuntimeError):
    """A conversion stopped on a bad sample (without ``--skip-bad``)."""

    def __init__(self, message: str, summary: "Summary"):
        super().__init__(message)
        self.summary = summary


@dataclass
class Summary:
    """What a conversion did."""

    written: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    """Already complete from an earlier run."""
    failed: dict[str, str] = field(default_factory=dict)
    """Token -> reason."""
    notes: Counter = field(default_factory=Counter)
    """Counted remarks, e.g. ``"no lidarseg: semantics 255"``."""

    def add_result(self, token: str, notes: list[str]) -> None:
        self.written.append(token)
        self.notes.update(notes)

    def text(self) -> str:
        lines = [
            f"written: {len(self.written)}, skipped (already complete): {len(self.skipped)}, "
            f"failed: {len(self.failed)}"
        ]
        for note, n in sorted(self.notes.items()):
            lines.append(f"  note ({n} samples): {note}")
        for tok, why in list(self.failed.items())[:50]:
            lines.append(f"  FAILED {tok}: {why}")
        if len(self.failed) > 50:
            lines.append(f"  ... and {len(self.failed) - 50} more (see conversion_summary.json)")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {
            "written": len(self.written),
            "skipped": len(self.skipped),
            "failed": self.failed,
            "notes": dict(self.notes),
        }


# The per-sample function of this process (set in the main process, or by ``_init_worker`` in a
# worker). Workers are spawned, not forked: forking after torch has used its OpenMP thread pool
# can hang the children.
_WORKER_FN: Callable[[str], list[str]] | None = None


def _init_worker(fn) -> None:
    global _WORKER_FN
    torch.set_num_threads(1)
    _WORKER_FN = fn


def _call_worker(token: str):
    try:
        return token, _WORKER_FN(token), None  # type: ignore[misc]
    except SampleError as e:
        return token, None, str(e)
    except Exception as e:  # unexpected: keep the traceback's last line and the token
        tb = traceback.format_exc(limit=-2).strip().splitlines()[-3:]
        return token, None, f"sample {token}: {type(e).__name__}: {e} [{' | '.join(tb)}]"


def run_conversion(
    tokens: list[str],
    convert_one: Callable[[str], list[str]],
    out_root: str | Path,
    skip_bad: bool = False,
    workers: int = 1,
    desc: str = "converting",
) -> Summary:
    """Run ``convert_one(token) -> notes`` over ``tokens``.

    ``convert_one`` writes the sample (its ``sample.json`` last) and returns a list of remarks for
    the summary; it raises ``SampleError`` (or any exception) for a bad sample. With ``workers > 1``
    it must be picklable (it is sent once to each spawned worker process). The summary is
    also written to ``out_root/conversion_summary.json``.
    """
    global _WORKER_FN
    out_root = Path(out_root)
    summary = Summary()
    todo = []
    for t in tokens:
        (summary.skipped if is_sample_complete(out_root, t) else todo).append(t)
    bar = tqdm(total=len(tokens), initial=len(summary.skipped), desc=desc, unit="sample",
               file=sys.stderr, dynamic_ncols=True)
    stop: str | None = None

    def handle(token, notes, err):
        nonlocal stop
        bar.update(1)
        if err is None:
            summary.add_result(token, notes)
            return
        summary.failed[token] = err
        log.warning("bad sample %s", err)
        if not skip_bad and stop is None:
            stop = err

    _WORKER_FN = convert_one
    try:
        if workers <= 1 or len(todo) <= 1:
            for t in todo:
                handle(*_call_worker(t))
                if stop:
                    break
        else:
            ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                                     initargs=(convert_one,)) as pool:
                pending = {pool.submit(_call_worker, t) for t in todo}
                while pending and not stop:
                    done, pending = wait(pending, return_when=FIRST_EXCEPTION, timeout=1.0)
                    for f in done:
                        handle(*f.result())
                for f in pending:
                    f.cancel()
                for f in pending:  # let already-running samples finish: nothing is half-written
                    if not f.cancelled():
                        handle(*f.result())
    finally:
        _WORKER_FN = None
        bar.close()
    atomic_write_json(out_root / "conversion_summary.json", summary.to_json())
    log.info("conversion summary\n%s", summary.text())
    if stop:
        raise ConversionError(
            f"stopped at a bad sample (rerun to resume, or pass --skip-bad): {stop}", summary
        )
    return summary


def nearest_offsets(count: int, before: int, after: int) -> list[int]:
    """The ``count`` frame offsets nearest to the current frame, taken in the order -1, +1, -2, +2, ...
    from those that exist (``before`` frames before it, ``after`` after it), sorted ascending. At a
    sequence's edge the other side makes up the count; fewer come back only when ``before + after < count``."""
    if count < 0:
        raise ValueError(f"neighbours: a count >= 0, got {count}")
    order = [o for m in range(1, max(before, after) + 1) for o in (-m, m) if -before <= o <= after]
    return sorted(order[:count])


def neighbour_views(offsets: list[int], cam2ego: list[np.ndarray], label_intrinsics: list[np.ndarray],
                    maps: list[dict]) -> dict:
    """The arrays of ``h3o.data.prepared.save_neighbours`` from K views: ``offsets`` (K,) int64,
    ``cam2ego`` (K, N, 4, 4) each view's cameras in the current ego frame, ``label_intrinsics``
    (K, N, 3, 3), and every key of ``maps`` (K dicts of (N, [C,] h, w) maps) stacked to (K, N, [C,] h, w)."""
    return {"offsets": np.asarray(offsets, np.int64), "cam2ego": np.stack(cam2ego),
            "label_intrinsics": np.stack(label_intrinsics), **{k: np.stack([m[k] for m in maps]) for k in maps[0]}}


def convert_splits(
    splits: dict[str, list[str]],
    convert_one: Callable[[str], list[str]],
    out_root: str | Path,
    skip_bad: bool = False,
    workers: int = 1,
    desc: str = "converting",
    estimated_normals: bool = False,
) -> Summary:
    """``run_conversion`` over the tokens of every split (in split order), then ``splits/<split>.txt`` of
    each split with its complete samples (a bad sample passed over with ``skip_bad`` is left out).

    ``estimated_normals``: warn that the normals come from LiDAR depth, not from precomputed maps.
    """
    if estimated_normals:
        log.warning("no --normals-dir: normals are estimated from densified LiDAR depth, a weaker "
                    "substitute for foundation-model normals (e.g. Metric3D v2) used by the paper")
    tokens = [t for toks in splits.values() for t in toks]
    summary = run_conversion(tokens, convert_one, out_root, skip_bad=skip_bad, workers=workers, desc=desc)
    for split, toks in splits.items():
        write_split(out_root, split, [t for t in toks if is_sample_complete(out_root, t)])
    return summary


def add_conversion_args(p: argparse.ArgumentParser, label_size: tuple[int, int], normals_help: str) -> None:
    """The options every converter's command line shares (label size, normals, bad samples, workers, limit)."""
    p.add_argument("--label-size", type=int, nargs=2, default=list(label_size), metavar=("H", "W"),
                   help="resolution of the 2D labels (depth, semantics, normals)")
    p.add_argument("--normals-dir", default=None, help=normals_help)
    p.add_argument("--skip-bad", action="store_true", help="record bad samples and go on")
    p.add_argument("--workers", type=int, default=1, help="converter processes")
    p.add_argument("--limit", type=int, default=0, help="convert only the first N samples")
    p.add_argument("-v", "--verbose", action="store_true")


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )


def read_json_table(path: Path) -> list[dict]:
    """A JSON table (list of records); errors name the file."""
    if not path.is_file():
        raise FileNotFoundError(f"missing table {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: corrupt JSON ({e})") from e
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a list of records, got {type(data).__name__}")
    return data


def run_cli(run, verbose: bool = False) -> int:
    """Set up logging (``verbose``: debug), run a converter's ``run() -> Summary`` and print the summary;
    the exit code of its CLI: 0 done, 1 a bad sample stopped the run (summary printed first), 2 bad
    input (missing table/folder)."""
    setup_logging(verbose)
    try:
        summary = run()
    except ConversionError as e:
        print(e.summary.text())
        print(f"error: {e}", file=sys.stderr)
        return 1
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(summary.text())
    return 0


def image_size(path, what: str) -> tuple[int, int]:
    """(W, H) of an image file, fully decoded so a truncated file is caught; errors name it and ``what``."""
    if not Path(path).is_file():
        raise SampleError(f"{what}missing image {path}")
    try:
        with Image.open(path) as im:
            im.load()
            return im.size
    except (OSError, ValueError) as e:
        raise SampleError(f"{what}corrupt image {path} ({e})") from e
