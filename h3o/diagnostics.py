"""Training diagnostics: how much each loss term pulls on the occupancy features.

``python -m h3o.diagnostics --conf FILE [--ckpt CKPT] [--batches N] [key=value ...]`` prints, for N
training batches of the config (a fresh model, or a checkpoint's), each weighted loss term's gradient
on the occupancy-head features: its norm, its share of the sum of norms, its cosine with the 3D loss's
gradient and the share of voxels it reaches at all. The rendered terms reach the 3D output only through
these features (the density and head volumes are 1x1x1 convolutions of them), so this is where 2D
supervision must compete with the 3D loss.
"""

from __future__ import annotations

import argparse
import sys

import torch

from h3o.config.cli import add_config_args, parse_config_args, user_errors
from h3o.config.schema import to_object
from h3o.data.datamodule import H3ODataModule, prepare_data_root
from h3o.data.prepared import read_meta
from h3o.data.synthetic import grid_preset
from h3o.data.synthetic.sample import exact_depth
from h3o.eval.label_stats import apply_class_weights
from h3o.eval.loading import load_weights_into
from h3o.eval.supervision import dataset_supervision
from h3o.lit.gradients import average_shares, feature_gradient_shares
from h3o.train.run import build_module


def format_shares(shares: dict[str, dict[str, float]]) -> str:
    lines = [f"{'term':<12}{'weight':>8}{'loss':>10}{'|grad|':>11}{'share':>8}{'cos(occ)':>10}{'voxels':>8}"]
    for name, s in shares.items():
        lines.append(
            f"{name:<12}{s['weight']:>8.3g}{s['loss']:>10.4f}{s['grad_norm']:>11.3e}{s['share'] * 100:>7.1f}%"
            f"{s['cos_occ']:>10.3f}{s['voxels_reached'] * 100:>7.1f}%"
        )
    return "\n".join(lines)


def supervision_of(cfg, n: int) -> dict[str, dict]:
    """``h3o.eval.supervision.dataset_supervision`` of the train and val splits under ``cfg``'s renderer rules."""
    meta = read_meta(cfg.data.root)
    g = cfg.model.grid
    synth = (meta.extra or {}).get("generator_version") is not None and cfg.data.synthetic is not None
    out = {}
    for split in (cfg.data.train_split, cfg.data.val_split):
        truth = (lambda i, s=split: exact_depth(cfg.data.synthetic, s, i, grid_preset(cfg.data.synthetic.grid))) if synth else None
        out[split] = dataset_supervision(cfg.data.root, split, n, g.range_min, g.range_max, g.voxel_size, cfg.model.renderer.surface_closing, truth)
    return out


def format_supervision(counts: dict[str, dict]) -> str:
    lines = []
    for split, c in counts.items():
        px = c["pixels"]
        lines.append(f"{split}: {c['samples']} samples, {px} label pixels")
        lines.append(f"  LiDAR points {c['lidar'] / px:.1%}, of them beyond the grid {c['lidar_beyond_grid'] / max(1, c['lidar']):.1%}; sky {c['sky'] / px:.1%}")
        if "dense" in c:
            lines.append(f"  dense labels {c['dense'] / px:.1%}; dense-only {c['dense_only'] / px:.1%}, kept by the beyond-grid rule "
                         f"{c['dense_only_kept'] / max(1, c['dense_only']):.1%}")
            if "dense_only_inside" in c:
                lines.append(f"  rule against the exact depth: {c['dense_only_inside'] / max(1, c['dense_only']):.1%} of the dense-only pixels lie in the grid; "
                             f"of the kept ones {c['dense_only_kept_inside'] / max(1, c['dense_only_kept']):.1%} do; "
                             f"{c['dense_only_kept_inside'] / max(1, c['dense_only_inside']):.1%} of those in the grid are kept")
        if "road_voxels" in c:
            lines.append(f"  driveable voxels inside mask_camera on the LiDAR surface: {c['road_voxels_on_surface'] / max(1, c['road_voxels']):.1%}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m h3o.diagnostics", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(p)
    p.add_argument("--ckpt", help="checkpoint whose weights to diagnose, under this command's config and key=value overrides "
                   "(loss weights, renderer, heads; the network itself must match); default: a freshly initialised model")
    p.add_argument("--batches", type=int, default=4, help="training batches to average over")
    p.add_argument("--supervision", type=int, default=0, metavar="N",
                   help="instead: count what the rendered supervision can reach on the first N samples of each split "
                   "(labelled pixels per source, sky and beyond-grid rays, the dense pixels the beyond-grid rule keeps, the "
                   "ground the LiDAR surface covers; on the synthetic benchmark also the rule against the exact depth)")
    args, dcfg = parse_config_args(p, argv)
    cfg = to_object(dcfg)
    torch.manual_seed(cfg.seed)
    with user_errors(p):
        prepare_data_root(cfg.data)
        source = apply_class_weights(cfg)  # the objective fit trains: the same class weights
        if source is not None:
            shown = [round(w, 2) for w in cfg.model.class_weights] if cfg.model.class_weights else "none"
            print(f"[h3o] class weights (log_inverse, from {source}): {shown}")
        if args.supervision:
            print(format_supervision(supervision_of(cfg, args.supervision)))
            return 0
        module = build_module(cfg)
        if args.ckpt:
            for d in load_weights_into(module, args.ckpt):
                print(f"[h3o] as configured now, not as trained: {d}")
        module.train()
        dm = H3ODataModule(cfg.data, labels=module.data_label_specs())
        dm.setup("fit")
        per_batch = []
        for i, batch in enumerate(dm.train_dataloader()):
            if i >= args.batches:
                break
            per_batch.append(feature_gradient_shares(module, batch))
    print(f"gradient of each weighted loss term on the occupancy features, mean over {len(per_batch)} training batches")
    print(format_shares(average_shares(per_batch)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
