"""``python -m h3o.fit --conf FILE [--conf FILE2] [key=value ...] [--resume]``: train, then evaluate.

The run folder ``out_dir/name`` receives the resolved ``config.yaml``, CSV and TensorBoard logs,
``checkpoints/last.ckpt`` and ``checkpoints/best-*.ckpt`` (by val mIoU) and ``results.json``.
This file parses the arguments; the procedure is ``h3o.train.run.fit``.

On SIGTERM (a scheduler's preemption notice) training stops after the current step, saves it to
``checkpoints/last.ckpt``, prints one line naming the step, skips the evaluation and exits with
status 143; the same command with ``--resume`` continues the run.
"""

from __future__ import annotations

import argparse
import sys

from h3o.config.cli import add_config_args, parse_config_args, user_errors


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m h3o.fit", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(parser)
    parser.add_argument("--resume", action="store_true", help="continue the run from its checkpoints/last.ckpt")
    parser.add_argument("--no-eval", action="store_true", help="skip the final evaluation")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args, dcfg = parse_config_args(parser, argv)
    # deferred: Lightning and the model, once the arguments are read
    from omegaconf import OmegaConf

    from h3o.train.run import Preempted, fit

    print(OmegaConf.to_yaml(dcfg), flush=True)
    with user_errors(parser, args.debug):
        try:
            fit(dcfg, resume=args.resume, evaluate=not args.no_eval)
        except Preempted as e:  # SIGTERM: one line naming the saved step, status 143
            print(e, file=sys.stderr, flush=True)
            return e.code
    return 0


if __name__ == "__main__":
    sys.exit(main())
