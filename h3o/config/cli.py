"""The config arguments of every command (``--conf FILE ... key=value ...``) and its one-line user errors."""

from __future__ import annotations

import argparse
import contextlib

from h3o.config.load import load_config
from h3o.core.structured import ConfigError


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
    """Parse ``--conf`` files plus free ``key=value`` overrides; returns (args, DictConfig)."""
    args, rest = parser.parse_known_args(argv)
    unknown_flags = [r for r in rest if r.startswith("-")]
    if unknown_flags:
        parser.error(f"unrecognised arguments: {' '.join(unknown_flags)}")
    try:
        cfg = load_config(args.conf, rest)
    except ConfigError as e:
        parser.exit(2, f"error: {e}\n")
    return args, cfg
