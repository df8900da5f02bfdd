"""Evaluation: ``python -m h3o.evaluate --pred-dir P --gt-dir G [--nusc-root R] [--json OUT]`` scores saved
predictions; ``python -m h3o.evaluate --conf FILE --ckpt CKPT [key=value ...] [--json OUT] [--viz N]`` scores a
checkpoint on the config's validation split (through ``Trainer.validate``, exact under DDP).

Scores a folder of predictions in the Occ3D submission format (``P/<token>.npz`` holding an integer
(200, 200, 16) array under ``semantics`` or ``arr_0``) against Occ3D ground truth
(``G/**/<token>/labels.npz`` with ``semantics`` and ``mask_camera``): per-class IoU and mIoU inside the
camera mask, reconstruction precision / recall / F-score (the official Occ3D definition), and RayIoU,
cast from SparseOcc's keyframe origins when ``--nusc-root`` gives the nuScenes tables and from one origin
otherwise (``rayiou_origins`` in the results says which).

This file parses the arguments; the scoring is ``h3o.metrics.saved`` (``score_samples``, the folder readers),
the model-based mode ``h3o.eval.validate``, the report and JSON ``h3o.metrics.report``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch.distributed as dist

from h3o.config.cli import user_errors
from h3o.config.dataset_match import check_against_dataset
from h3o.config.load import load_config
from h3o.config.schema import to_object
from h3o.core.geometry import grid_shape
from h3o.core.hardware import resolve_and_report
from h3o.core.structured import ConfigError
from h3o.data.classes import OCC3D_CLASSES, OCC3D_FREE
from h3o.data.prepared import read_meta
from h3o.eval.loading import load_module, prepare_for_inference
from h3o.eval.validate import evaluate_module_on_split, write_viz
from h3o.lit.checkpoints import read_compatible
from h3o.metrics.report import print_report, write_json
from h3o.metrics.saved import (
    EvaluationInputError,
    baseline_from_gt_dir,
    keyframe_ray_origins,
    load_pred_dir_samples,
    scan_pred_dir,
    score_samples,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m h3o.evaluate",
        description="Score Occ3D-format predictions (mIoU, precision/recall/F-score, RayIoU).",
    )
    p.add_argument("--pred-dir", type=Path, help="folder of <token>.npz predictions (uint8 X x Y x Z)")
    p.add_argument("--gt-dir", type=Path, help="Occ3D GT folder holding **/<token>/labels.npz")
    p.add_argument("--conf", action="append", default=[], help="config of the run (model-based mode; repeatable, then key=value overrides)")
    p.add_argument("--ckpt", type=Path, help="checkpoint written by h3o.fit (model-based mode)")
    p.add_argument("--json", type=Path, help="also write the results (percent) to this JSON file")
    p.add_argument("--no-rayiou", action="store_true", help="skip RayIoU (the slowest metric)")
    p.add_argument("--nusc-root", type=Path,
                   help="nuScenes root with the JSON tables: RayIoU from SparseOcc's keyframe origins (else one origin)")
    p.add_argument("--nusc-version", help="table folder under --nusc-root (default: the only <version>/sample.json)")
    p.add_argument("--limit", type=int, help="score only the first N prediction tokens (sorted)")
    p.add_argument("--baseline-gt-dir", type=Path, help="training GT folder: also score the height baseline")
    p.add_argument("--range-min", type=float, nargs=3, default=[-40.0, -40.0, -1.0], metavar=("X", "Y", "Z"))
    p.add_argument("--range-max", type=float, nargs=3, default=[40.0, 40.0, 5.4], metavar=("X", "Y", "Z"))
    p.add_argument("--voxel-size", type=float, default=0.4)
    p.add_argument("--viz", type=int, default=0, metavar="N", help="model-based mode: also write h3o.viz.figures pictures of the first N samples")
    p.add_argument("--viz-dir", type=Path, help="folder of the --viz pictures (default: viz/ in the checkpoint's run folder)")
    p.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    return p


def main(argv=None) -> dict:
    parser = build_parser()
    args, overrides = parser.parse_known_args(argv)
    if args.pred_dir is None and args.gt_dir is None:
        if args.conf or args.ckpt:
            return evaluate_checkpoint_cli(parser, args, overrides)
        parser.error("give --pred-dir P --gt-dir G, or --conf FILE --ckpt CKPT")
    if overrides:
        parser.error(f"unrecognised arguments: {' '.join(overrides)}")
    if args.pred_dir is None or args.gt_dir is None:
        parser.error("--pred-dir and --gt-dir go together")
    if args.limit is not None and args.limit < 1:
        parser.error("--limit must be >= 1")
    try:
        shape = grid_shape(args.range_min, args.range_max, args.voxel_size)
    except ValueError as e:
        parser.error(str(e))
    class_names, free_id = OCC3D_CLASSES, OCC3D_FREE
    try:
        pairs = scan_pred_dir(args.pred_dir, args.gt_dir, shape, args.limit)
        origins = None
        if args.nusc_root is not None and not args.no_rayiou:
            origins = keyframe_ray_origins(args.nusc_root, args.nusc_version, [t for t, *_ in pairs])
        layers = None
        if args.baseline_gt_dir is not None:
            layers = baseline_from_gt_dir(args.baseline_gt_dir, shape, len(class_names), free_id)
        results = score_samples(
            load_pred_dir_samples(pairs, len(class_names), origins),
            class_names=class_names,
            free_id=free_id,
            voxel_size=args.voxel_size,
            range_min=args.range_min,
            compute_rayiou=not args.no_rayiou,
            baseline_layers=layers,
            progress=sys.stderr.isatty(),
        )
    except EvaluationInputError as e:
        parser.error(str(e))
    if origins is not None and results.get("rayiou_origins") == "given":
        results["rayiou_origins"] = "sparseocc_keyframes"
    print_report(results, class_names)
    if args.json is not None:
        write_json(results, args.json)
    return results


def evaluate_checkpoint_cli(parser, args, overrides) -> dict:
    """Model-based mode: score ``--ckpt`` on the config's validation split (DDP-capable)."""
    if not args.conf or args.ckpt is None:
        parser.error("the model-based mode needs both --conf FILE and --ckpt CKPT")
    bad = [o for o in overrides if o.startswith("-")]
    if bad:
        parser.error(f"unrecognised arguments: {' '.join(bad)}")
    try:
        cfg = to_object(load_config(args.conf, overrides))
    except ConfigError as e:
        parser.exit(2, f"error: {e}\n")
    try:
        read_meta(cfg.data.root)
    except (FileNotFoundError, ValueError) as e:
        parser.exit(2, f"error: data.root: {e}\n")
    # before any work: 'auto' -> the device's precision (an emulated bf16 warns)
    cfg.trainer.precision, _ = resolve_and_report(cfg.trainer.precision, cfg.trainer.accelerator)
    with user_errors(parser, args.debug):
        check_against_dataset(cfg)
        module = prepare_for_inference(load_module(read_compatible(args.ckpt, cfg.model)))  # the file is read once, safely
        results = evaluate_module_on_split(cfg, args.ckpt, module=module, rayiou=not args.no_rayiou)
        if args.json is not None:
            if not (dist.is_available() and dist.is_initialized()) or dist.get_rank() == 0:
                write_json(results, args.json)
        if args.viz > 0:
            write_viz(cfg, args.ckpt, args.viz, args.viz_dir, results, module=module)
    return results


if __name__ == "__main__":
    main()
