"""The command-line options and checks that ``python -m h3o.bench`` and ``python -m h3o.bench.gpu_check``
share (device, repeats, label size, quick, isolation, JSON output)."""

from __future__ import annotations

import argparse

from h3o.config.cli import add_config_args


def measurement_parser(prog: str, description: str, device: str, device_help: str, repeats: int, repeats_help: str,
                       quick_help: str, isolate_help: str) -> argparse.ArgumentParser:
    """A command's parser with the config options (``--conf``, ``key=value``) and ``--device``,
    ``--repeats``, ``--label-size``, ``--quick``, ``--no-isolate``, ``--json`` at the command's defaults
    and help texts; the command adds its own options."""
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(p)
    p.add_argument("--device", default=device, help=device_help)
    p.add_argument("--repeats", type=int, default=repeats, help=repeats_help)
    p.add_argument("--label-size", type=int, nargs=2, metavar=("H", "W"), help="2D label resolution (default image/4)")
    p.add_argument("--quick", action="store_true", help=quick_help)
    p.add_argument("--no-isolate", action="store_true", help=isolate_help)
    p.add_argument("--json", metavar="OUT", help="write the result as JSON")
    return p


def check_measurement_args(p: argparse.ArgumentParser, args: argparse.Namespace, no_gpu_hint: str = "") -> None:
    """Exit with a one-line error for a CUDA ``--device`` without a GPU (code 2) or ``--repeats`` < 1."""
    # deferred: torch, once the arguments are read (the parser above builds without it)
    import torch

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.exit(2, f"error: --device {args.device} but torch sees no GPU{no_gpu_hint}\n")
    if args.label_size is not None and min(args.label_size) < 1:
        p.error(f"--label-size must be two positive sizes, got {args.label_size}")
    if args.repeats < 1:
        p.error("--repeats must be >= 1")
