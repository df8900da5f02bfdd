"""The config arguments of every command (``--conf FILE ... key=value ...``) and its one-line user errors."""

from __future__ import annotations

import argparse
import contextlib
from typing import TYPE_CHECKING

from h3o.data.classes import OCC3D_RANGE_MAX, OCC3D_RANGE_MIN, OCC3D_VOXEL_SIZE

if TYPE_CHECKING:
    from h3o.config.schema import Config


@contextlib.contextmanager
def user_errors(parser: argparse.ArgumentParser, debug: bool = False):
    """Report a user-facing error (bad data, checkpoint, config) as one ``error:`` line and exit.

    Exit code 2 for something missing (FileNotFoundError), 1 for bad content. ``debug`` re-raises, so
    the traceback shows. Errors raised in DataLoader workers arrive with the worker's traceback in
    their message: only its last line (the original message) is shown.
    """
    try:
        yield
    except (FileNotFoundError, ValueError, FloatingPointError, OSError) as e:
        if debug:
            raise
        parser.exit(2 if isinstance(e, FileNotFoundError) else 1, f"error: {one_line(e)}\n")


def one_line(e: BaseException) -> str:
    msg = str(e).strip()
    if "Original Traceback" in msg:  # re-raised from a DataLoader worker: "...\nValueError: <message>"
        last = msg.splitlines()[-1]
        msg = last.split(": ", 1)[1] if ": " in last else last
    lines = msg.splitlines()
    return lines[0] if lines else type(e).__name__


def add_config_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--conf", action="append", default=[], metavar="FILE", help="YAML config (repeatable; later files win)")


def parse_config_args(parser: argparse.ArgumentParser, argv=None):
    """Parse ``--conf`` files plus free ``key=value`` overrides; returns (args, DictConfig), the
    overrides kept as ``args.overrides`` (a command that builds a second config from the same files)."""
    args, rest = parser.parse_known_args(argv)
    args.overrides = list(rest)
    unknown_flags = [r for r in rest if r.startswith("-")]
    if unknown_flags:
        parser.error(f"unrecognised arguments: {' '.join(unknown_flags)}")
    # deferred: the schema imports torch and Lightning; --help and a wrong flag answer without them
    from h3o.config.load import load_config
    from h3o.core.structured import ConfigError

    try:
        cfg = load_config(args.conf, rest)
    except ConfigError as e:
        parser.exit(2, f"error: {e}\n")
    return args, cfg


def add_grid_args(parser: argparse.ArgumentParser, scope: str) -> None:
    """``--range-min``, ``--range-max`` and ``--voxel-size``: the grid of a bare Occ3D folder (a prepared dataset
    names its own in meta.json), used where ``scope`` says; None when not given (then Occ3D's)."""
    xyz = {"type": float, "nargs": 3, "metavar": ("X", "Y", "Z")}
    def corner(v) -> str:
        return " ".join(f"{x:g}" for x in v)

    parser.add_argument("--range-min", **xyz, help=f"{scope}: the grid's lower corner (default {corner(OCC3D_RANGE_MIN)})")
    parser.add_argument("--range-max", **xyz, help=f"{scope}: the grid's upper corner (default {corner(OCC3D_RANGE_MAX)})")
    parser.add_argument("--voxel-size", type=float, help=f"{scope}: the voxel edge in metres (default {OCC3D_VOXEL_SIZE:g})")


def load_run_config(parser: argparse.ArgumentParser, conf: list[str], overrides: list[str], device: str | None = None,
                    device_key: str = "trainer.accelerator") -> tuple[Config, str]:
    """The block every command that runs a trained model on a dataset starts with: the validated config of
    ``--conf`` files and ``key=value`` overrides, its ``data.root`` checked to hold a prepared dataset, and
    ``trainer.precision`` resolved for the device the command computes on.

    ``device``: that device ('cpu', 'cuda[:i]', 'gpu', 'auto'), set by the option ``device_key`` names:
    '--device' where the command runs the model itself; None (the default) for ``trainer.accelerator``,
    where a Lightning Trainer does. Returns (config, resolved precision). A bad config, a missing dataset or a CUDA device without
    a GPU exits with status 2 and one line naming the key.
    """
    # deferred: torch, Lightning and the dataset reader, only once the command's arguments are read
    import torch

    from h3o.config.load import load_config
    from h3o.config.schema import to_object
    from h3o.core.hardware import accelerator_of, resolve_and_report
    from h3o.core.structured import ConfigError
    from h3o.data.prepared import read_meta

    try:
        cfg = to_object(load_config(conf, overrides))
    except ConfigError as e:
        parser.exit(2, f"error: {e}\n")
    try:
        read_meta(cfg.data.root)
    except (FileNotFoundError, ValueError) as e:
        parser.exit(2, f"error: data.root: {e}\n")
    if device is None:
        device, device_key = cfg.trainer.accelerator, "trainer.accelerator"
    accelerator = "cuda" if str(device).startswith(("cuda", "gpu")) else accelerator_of(device)
    if accelerator == "cuda" and not torch.cuda.is_available():
        parser.exit(2, f"error: {device_key} {device}: torch sees no GPU on this machine\n")
    # before any work: 'auto' -> the device's precision (an emulated bf16 warns)
    precision, _ = resolve_and_report(cfg.trainer.precision, accelerator)
    return cfg, precision
