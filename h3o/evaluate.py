"""Evaluation: ``python -m h3o.evaluate --pred-dir P --gt-dir G [--split S | --tokens FILE] [--nusc-root R] [--json OUT]``
scores saved predictions; ``python -m h3o.evaluate --conf FILE --ckpt CKPT [key=value ...] [--json OUT] [--viz N]``
scores a checkpoint on the config's validation split (through ``Trainer.validate``, exact under DDP).

Saved predictions: a folder of ``P/<token>.npz`` files in the Occ3D submission format (an integer (X, Y, Z)
array under ``semantics`` or ``arr_0``), scored against the ground truth ``G``: a prepared dataset (its
``meta.json`` gives the grid, the classes and the free id, ``splits/*.txt`` the splits) or an Occ3D folder
(``G/**/<token>/labels.npz`` with ``semantics`` and ``mask_camera``; the grid is Occ3D's unless
``--range-min/--range-max/--voxel-size`` say otherwise, and nuScenes' scene lists name its splits). The samples
scored are those of ``--split`` (default ``val`` where the layout names splits, else every sample) or of
``--tokens FILE``; each must have a prediction, and predictions of G's other samples are left out (a
prediction of a token G does not hold is an error). The scores are
validation's: per-class IoU and mIoU inside the camera mask, reconstruction precision / recall / F-score (the
official Occ3D definition), RayIoU, and SemanticKITTI's SSC scores for its labels. RayIoU is cast from
SparseOcc's keyframe origins when ``--nusc-root`` gives the nuScenes tables and from one origin otherwise
(``rayiou_origins`` in the results says which).

This file parses the arguments; the ground truth is ``h3o.metrics.ground_truth``, the scoring
``h3o.metrics.saved``, the model-based mode ``h3o.eval.validate``, the report and JSON ``h3o.metrics.report``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from h3o.config.cli import add_grid_args, load_run_config, user_errors
from h3o.data.classes import OCC3D_RANGE_MAX, OCC3D_RANGE_MIN, OCC3D_VOXEL_SIZE


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m h3o.evaluate",
        description="Score Occ3D-format predictions (mIoU, precision/recall/F-score, RayIoU).",
    )
    p.add_argument("--pred-dir", type=Path, help="folder of <token>.npz predictions (uint8 X x Y x Z)")
    p.add_argument("--gt-dir", type=Path, help="the ground truth: a prepared dataset (meta.json) or an Occ3D folder holding **/<token>/labels.npz")
    p.add_argument("--split", help="score this split of --gt-dir (default: val where the layout names splits, else every sample)")
    p.add_argument("--tokens", type=Path, metavar="FILE", help="score the samples listed in FILE (one token a line) instead of a split")
    p.add_argument("--conf", action="append", default=[], help="config of the run (model-based mode; repeatable, then key=value overrides)")
    p.add_argument("--ckpt", type=Path, help="checkpoint written by h3o.fit (model-based mode)")
    p.add_argument("--json", type=Path, help="also write the results (percent) to this JSON file")
    p.add_argument("--no-rayiou", action="store_true", help="skip RayIoU (the slowest metric)")
    p.add_argument("--nusc-root", type=Path,
                   help="nuScenes root with the JSON tables: RayIoU from SparseOcc's keyframe origins (else one origin)")
    p.add_argument("--nusc-version", help="table folder under --nusc-root (default: the only <version>/sample.json)")
    p.add_argument("--limit", type=int, help="score only the first N (sorted) samples that have a prediction")
    p.add_argument("--baseline-gt-dir", type=Path,
                   help="GT folder to fit the height baseline on (its train split where it names splits) and score it too")
    add_grid_args(p, "grid of an Occ3D --gt-dir")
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
    if args.split is not None and args.tokens is not None:
        parser.error("give --split or --tokens, not both")
    # deferred: torch and the metrics, once the arguments are read
    from h3o.core.geometry import grid_shape
    from h3o.metrics.ground_truth import choose_tokens, read_ground_truth
    from h3o.metrics.report import print_report, write_json
    from h3o.metrics.saved import (
        EvaluationInputError,
        baseline_from_ground_truth,
        keyframe_ray_origins,
        load_pred_dir_samples,
        scan_pred_dir,
        score_samples,
    )

    if args.range_min is not None or args.range_max is not None or args.voxel_size is not None:
        try:
            grid_shape(args.range_min or OCC3D_RANGE_MIN, args.range_max or OCC3D_RANGE_MAX, args.voxel_size or OCC3D_VOXEL_SIZE)
        except ValueError as e:
            parser.error(str(e))
    try:
        gt = read_ground_truth(args.gt_dir, args.range_min, args.range_max, args.voxel_size)
        tokens, what = choose_tokens(gt, args.split, args.tokens)
        pairs, left_out = scan_pred_dir(args.pred_dir, gt, tokens, args.limit)
        if left_out:
            print(f"[h3o.evaluate] {len(left_out)} prediction(s) of samples outside {what} are not scored", file=sys.stderr)
        origins = None
        if args.nusc_root is not None and not args.no_rayiou:
            origins = keyframe_ray_origins(args.nusc_root, args.nusc_version, [t for t, *_ in pairs])
        elif not args.no_rayiou and gt.dataset == "occ3d-nuscenes":
            print("[h3o.evaluate] RayIoU from one origin per sample; --nusc-root R casts it from SparseOcc's "
                  "keyframe origins, as published", file=sys.stderr)
        layers = None
        if args.baseline_gt_dir is not None:
            base_gt = read_ground_truth(args.baseline_gt_dir, args.range_min, args.range_max, args.voxel_size)
            layers = baseline_from_ground_truth(base_gt, gt.shape)
        results = score_samples(
            load_pred_dir_samples(pairs, len(gt.class_names), origins),
            class_names=gt.class_names,
            free_id=gt.free_id,
            voxel_size=gt.voxel_size,
            range_min=gt.range_min,
            compute_rayiou=not args.no_rayiou,
            baseline_layers=layers,
            progress=sys.stderr.isatty(),
        )
    except EvaluationInputError as e:
        parser.error(str(e))
    if origins is not None and results.get("rayiou_origins") == "given":
        results["rayiou_origins"] = "sparseocc_keyframes"
    results["scored"] = what
    print(f"[h3o.evaluate] {results['num_samples']} samples: {what}")
    print_report(results, gt.class_names)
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
    if args.split is not None or args.tokens is not None:
        parser.error("--split and --tokens choose saved predictions' samples; the model-based mode scores data.val_split")
    if args.nusc_root is not None or args.nusc_version is not None:
        parser.error("--nusc-root and --nusc-version give saved predictions' ray origins; the model-based mode casts "
                     "RayIoU as validation does")
    # deferred: Lightning and the model, once the arguments are read
    import torch.distributed as dist

    from h3o.config.dataset_match import check_against_dataset
    from h3o.eval.loading import load_module, prepare_for_inference, training_data_of
    from h3o.eval.validate import evaluate_module_on_split, write_viz
    from h3o.lit.checkpoints import read_compatible
    from h3o.metrics.report import write_json

    cfg, precision = load_run_config(parser, args.conf, overrides)
    cfg.trainer.precision = precision
    with user_errors(parser, args.debug):
        check_against_dataset(cfg)
        module = prepare_for_inference(load_module(read_compatible(args.ckpt, cfg.model)))  # the file is read once, safely
        # the training split as the checkpoint's run saw it (its 3D-label budget), not as this command's config says
        train_data, changed, run_config = training_data_of(args.ckpt, cfg.data)
        if run_config is None:
            print(f"[h3o] no config.yaml of a run beside {args.ckpt}: the training-split counts and the height baseline "
                  "follow this command's data.* settings", flush=True)
        elif changed:
            print(f"[h3o] the checkpoint's run trained with {', '.join(changed)} ({run_config}): the training-split counts "
                  "and the height baseline follow it", flush=True)
        results = evaluate_module_on_split(cfg, args.ckpt, module=module, rayiou=not args.no_rayiou, train_data=train_data)
        if args.json is not None:
            if not (dist.is_available() and dist.is_initialized()) or dist.get_rank() == 0:
                write_json(results, args.json)
        if args.viz > 0:
            write_viz(cfg, args.ckpt, args.viz, args.viz_dir, results, module=module)
    return results


if __name__ == "__main__":
    main()
