"""``python -m h3o.predict --conf FILE --ckpt CKPT --out DIR [--split val]``: write Occ3D submission files.

One ``<token>.npz`` per sample holding ``semantics``, a uint8 (X, Y, Z) array of class ids indexed
[x, y, z] (Occ3D's layout). Files are written atomically and existing ones are skipped, so an
interrupted run continues where it stopped.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from tqdm import tqdm

from h3o.config.cli import add_config_args, load_run_config, user_errors
from h3o.config.dataset_match import check_against_dataset
from h3o.core.io import make_dir, save_npz_atomic
from h3o.eval.loading import dataset_for, load_module, predict_split, prepare_for_inference, with_decision
from h3o.lit.checkpoints import read_compatible


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m h3o.predict", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(parser)
    parser.add_argument("--ckpt", required=True, help="checkpoint written by h3o.fit")
    parser.add_argument("--out", required=True, type=Path, help="output folder for <token>.npz files")
    parser.add_argument("--split", default=None, help="split to predict (default: data.val_split)")
    parser.add_argument("--device", default="cpu", help="device to run the model on (cpu, cuda[:i])")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    args, overrides = parser.parse_known_args(argv)
    bad = [o for o in overrides if o.startswith("-")]
    if bad:
        parser.error(f"unrecognised arguments: {' '.join(bad)}")
    cfg, precision = load_run_config(parser, args.conf, overrides, args.device, "--device")
    with user_errors(parser, args.debug):  # an unsafe/non-finite checkpoint or a corrupt sample: one line
        check_against_dataset(cfg)
        module = with_decision(prepare_for_inference(load_module(read_compatible(args.ckpt, cfg.model))), cfg.model.decision)
        ds = dataset_for(cfg.data, args.split)
        make_dir(args.out)
        todo = [i for i, t in enumerate(ds.tokens) if not (args.out / f"{t}.npz").is_file()]
        print(f"[h3o.predict] {len(ds.tokens) - len(todo)} of {len(ds.tokens)} predictions already in {args.out}")
        sub = torch.utils.data.Subset(ds, todo)
        for s in tqdm(predict_split(module, sub, device=args.device, precision=precision), total=len(todo), desc="predict", file=sys.stderr):
            save_npz_atomic(args.out / f"{s['token']}.npz", semantics=s["pred"].numpy())
    return 0


if __name__ == "__main__":
    sys.exit(main())
