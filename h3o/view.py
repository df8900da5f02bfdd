"""Interactive 3D viewer: ``python -m h3o.view --conf FILE --ckpt CKPT --out DIR [--limit N | --tokens T ...]
[key=value ...]`` runs a checkpoint on the config's validation split; ``python -m h3o.view --pred-dir P --gt-dir G
--out DIR [--data-root ROOT]`` shows saved Occ3D-format predictions (the files ``h3o.evaluate --pred-dir`` scores).

Writes one self-contained ``DIR/<token>.html`` per sample that opens offline in any browser with WebGL (no
server, no network): ground truth, prediction and error (missed, false occupied, wrong class) as switchable
voxel layers in the Occ3D colours, per-class toggles, mask_camera on or off, the ego car and the camera
frustums with their images. Drag to orbit, right-drag to pan, wheel to zoom. See docs/VIEWER.md.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from h3o.config.cli import add_grid_args, load_run_config, user_errors


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m h3o.view", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="folder for the <token>.html files")
    p.add_argument("--conf", action="append", default=[], help="config of the run (checkpoint mode; repeatable, then key=value overrides)")
    p.add_argument("--ckpt", type=Path, help="checkpoint written by h3o.fit (checkpoint mode)")
    p.add_argument("--split", help="checkpoint mode: split to view (default: data.val_split)")
    p.add_argument("--device", default="cpu", help="checkpoint mode: device to run the model on")
    p.add_argument("--pred-dir", type=Path, help="folder of <token>.npz predictions (uint8 X x Y x Z under 'semantics' or 'arr_0')")
    p.add_argument("--gt-dir", type=Path, help="the ground truth: a prepared dataset (meta.json) or an Occ3D folder holding **/<token>/labels.npz")
    p.add_argument("--data-root", type=Path,
                   help="folder mode: a prepared dataset of these samples (grid, classes, cameras and images; default --gt-dir where it is one)")
    add_grid_args(p, "folder mode without --data-root")
    p.add_argument("--tokens", nargs="+", metavar="TOKEN", help="the samples to view (default: the first --limit)")
    p.add_argument("--limit", type=int, default=1, help="view the first N samples (default 1)")
    p.add_argument("--no-images", dest="images", action="store_false", help="do not embed the camera images")
    p.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    return p


def main(argv=None) -> list[Path]:
    parser = build_parser()
    args, overrides = parser.parse_known_args(argv)
    bad = [o for o in overrides if o.startswith("-")]
    if bad:
        parser.error(f"unrecognised arguments: {' '.join(bad)}")
    if args.limit < 1:
        parser.error("--limit must be >= 1")
    # deferred: torch and the model, once the arguments are read
    from h3o.eval.viewer_sources import checkpoint_payloads, folder_payloads
    from h3o.viz.viewer_page import write_viewer

    folder_mode = args.pred_dir is not None or args.gt_dir is not None
    if folder_mode == bool(args.conf or args.ckpt):
        parser.error("give --conf FILE --ckpt CKPT (checkpoint mode), or --pred-dir P --gt-dir G (folder mode)")
    if folder_mode:
        if args.pred_dir is None or args.gt_dir is None:
            parser.error("--pred-dir and --gt-dir go together")
        if overrides:
            parser.error(f"key=value overrides belong to the checkpoint mode: {' '.join(overrides)}")
        payloads = folder_payloads(args.pred_dir, args.gt_dir, tokens=args.tokens, limit=args.limit, data_root=args.data_root,
                                   range_min=args.range_min, range_max=args.range_max, voxel_size=args.voxel_size, images=args.images)
    else:
        if not args.conf or args.ckpt is None:
            parser.error("the checkpoint mode needs both --conf FILE and --ckpt CKPT")
        cfg, precision = load_run_config(parser, args.conf, overrides, args.device, "--device")
        payloads = checkpoint_payloads(cfg, args.ckpt, split=args.split, tokens=args.tokens, limit=args.limit, device=args.device,
                                       precision=precision, images=args.images)
    written = []
    with user_errors(parser, args.debug):  # a bad file, token or checkpoint: one line naming it
        t = time.perf_counter()
        for payload in payloads:
            path = write_viewer(args.out / f"{payload['token']}.html", payload)
            written.append(path)
            print(f"[h3o.view] {path} ({path.stat().st_size / 1e6:.1f} MB, {payload['voxels']['count']} voxels, "
                  f"{time.perf_counter() - t:.1f} s)")
            t = time.perf_counter()
    return written


if __name__ == "__main__":
    main()
