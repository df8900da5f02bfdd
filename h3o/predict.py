"""``python -m h3o.predict --conf FILE --ckpt CKPT --out DIR [--split val | --frames FRAMES]``: write Occ3D
prediction files.

One ``<token>.npz`` per sample holding ``semantics``, a uint8 (X, Y, Z) array of class ids indexed
[x, y, z] (Occ3D's layout). Files are written atomically and existing ones are skipped, so an
interrupted run continues where it stopped.

``--split`` (default data.val_split) predicts a split of the config's dataset. ``--frames FRAMES`` predicts
your own camera frames instead: FRAMES/calibration.json (or .yaml) and FRAMES/<frame>/<camera>.jpg
(docs/FORMAT.md, "Your own frames"); it writes DIR/<frame>.npz and the frame's 3D viewer page
DIR/<frame>.html (--no-pages: none). The config's data.root names the dataset the model was trained on:
its camera count and, where data.transform.image_size is [0, 0], its image size, to which the frames
are resized.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from h3o.config.cli import add_config_args, load_run_config, user_errors


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m h3o.predict", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(parser)
    parser.add_argument("--ckpt", required=True, help="checkpoint written by h3o.fit")
    parser.add_argument("--out", required=True, type=Path, help="output folder for <token>.npz files")
    parser.add_argument("--split", default=None, help="split to predict (default: data.val_split)")
    parser.add_argument("--frames", type=Path, metavar="FRAMES",
                        help="predict the frames of this folder (calibration file + <frame>/<camera>.jpg) instead of a split")
    parser.add_argument("--no-pages", dest="pages", action="store_false", help="with --frames: write no viewer pages")
    parser.add_argument("--device", default="cpu", help="device to run the model on (cpu, cuda[:i])")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    return parser


def predict_dataset(args, cfg, precision: str) -> None:
    """Write ``<token>.npz`` for the samples of a split of the config's dataset not yet in ``args.out``."""
    import torch
    from tqdm import tqdm

    from h3o.config.dataset_match import check_against_dataset
    from h3o.core.io import make_dir, save_npz_atomic
    from h3o.eval.loading import dataset_for, load_module, predict_split, prepare_for_inference, with_decision
    from h3o.lit.checkpoints import read_compatible

    check_against_dataset(cfg)
    module = with_decision(prepare_for_inference(load_module(read_compatible(args.ckpt, cfg.model))), cfg.model.decision)
    ds = dataset_for(cfg.data, args.split)
    make_dir(args.out)
    todo = [i for i, t in enumerate(ds.tokens) if not (args.out / f"{t}.npz").is_file()]
    print(f"[h3o.predict] {len(ds.tokens) - len(todo)} of {len(ds.tokens)} predictions already in {args.out}")
    sub = torch.utils.data.Subset(ds, todo)
    for s in tqdm(predict_split(module, sub, device=args.device, precision=precision), total=len(todo), desc="predict", file=sys.stderr):
        save_npz_atomic(args.out / f"{s['token']}.npz", semantics=s["pred"].numpy())


def predict_frames(args, cfg, precision: str) -> None:
    """Write ``<frame>.npz`` (and ``<frame>.html``) for the frames of ``args.frames`` not yet in ``args.out``.
    The whole folder is checked before the model runs."""
    from tqdm import tqdm

    from h3o.core.io import make_dir, save_npz_atomic
    from h3o.eval.frames import frame_page, frames_dataset
    from h3o.eval.frames import predict_frames as run
    from h3o.viz.viewer_page import write_viewer

    ds = frames_dataset(cfg, args.frames)
    make_dir(args.out)

    def done(frame: str) -> bool:
        return (args.out / f"{frame}.npz").is_file() and (not args.pages or (args.out / f"{frame}.html").is_file())

    todo = [i for i, f in enumerate(ds.tokens) if not done(f)]
    print(f"[h3o.predict] {len(ds.tokens)} frames of {len(ds.folder.cameras)} cameras in {args.frames}; "
          f"{len(ds.tokens) - len(todo)} already in {args.out}")
    source = f"prediction of {args.ckpt} on the frames of {args.frames}"
    for i, pred in tqdm(run(cfg, args.ckpt, ds, todo, args.device, precision), total=len(todo), desc="predict", file=sys.stderr):
        frame = ds.tokens[i]
        if args.pages:
            write_viewer(args.out / f"{frame}.html", frame_page(ds, i, pred, source))
        save_npz_atomic(args.out / f"{frame}.npz", semantics=pred.numpy())


def main(argv=None) -> int:
    parser = build_parser()
    args, overrides = parser.parse_known_args(argv)
    bad = [o for o in overrides if o.startswith("-")]
    if bad:
        parser.error(f"unrecognised arguments: {' '.join(bad)}")
    if args.frames is not None and args.split is not None:
        parser.error("--split and --frames exclude each other (a split of the dataset, or a folder of frames)")
    if args.frames is None and not args.pages:
        parser.error("--no-pages goes with --frames")
    cfg, precision = load_run_config(parser, args.conf, overrides, args.device, "--device")
    with user_errors(parser, args.debug):  # an unsafe/non-finite checkpoint, a corrupt sample, a bad frame: one line
        if args.frames is not None:
            predict_frames(args, cfg, precision)
        else:
            predict_dataset(args, cfg, precision)
    return 0


if __name__ == "__main__":
    sys.exit(main())
