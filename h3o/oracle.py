"""``python -m h3o.oracle --conf FILE [--scenes 4] [--steps 300] [key=value ...]``: the ceiling of the 2D labels.

Fits a free per-voxel logit volume to each of the first validation scenes' 2D labels through the config's
renderer and rendered losses (no network, no 3D label; ``h3o.eval.oracle``) and prints the mIoU inside
mask_camera that the fitted volume reaches, per scene, on average and pooled over the scenes (one confusion
matrix), with the geometry (occupied versus free: IoU, precision, recall inside mask_camera) and the class
accuracy on the geometric hits apart: where the labels' information is lost, in where matter is or in what it is. ``--json`` is written after every
scene, and a run with the same config, steps and lr resumes from it (the fits are seeded). The config's ray budget
(``model.renderer.rays_per_sample``), label sources (``model.aux``) and free-space rules apply, so
``model.renderer.rays_per_sample=0`` or ``--conf conf/experiments/dense_semantics.yaml`` measure the
ceiling under those settings, and ``data.neighbour_views: K`` (``conf/experiments/neighbour_views.yaml``)
adds the rays of K neighbouring poses. ``--json`` writes the results.

``--placement`` fits nothing: it places the LiDAR 2D labels straight into the voxels their points lie in
(``h3o.eval.oracle.place_labels``: a voxel takes the most frequent class of its points, every other voxel
is free; the config's heads and ray budget do not apply, ``data.neighbour_views`` does) and scores that
volume the same way: what the labelled points themselves say about the scene's voxels.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

from h3o.config.cli import add_config_args, parse_config_args, user_errors

if TYPE_CHECKING:
    from h3o.eval.oracle import OracleResult


def finished_scenes(path: str | None, settings: dict) -> dict[str, OracleResult]:
    """The scenes a previous run with the same ``settings`` (resolved config, steps, lr) wrote to ``path``:
    token -> result; none where the file is absent. A file of other settings is refused (naming what
    differs), never overwritten."""
    # deferred: torch and the renderer, once the arguments are read
    from h3o.eval.oracle import OracleResult

    if not path or not Path(path).is_file():
        return {}
    try:
        old = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable oracle result ({e}); move it away to start afresh") from e
    if old.get("settings") != settings:
        theirs = old.get("settings") or {}
        differ = [k for k in ("steps", "lr", "method") if theirs.get(k) != settings.get(k)]
        cfg_old, cfg_new = theirs.get("config") or {}, settings["config"]
        differ += [f"config.{k}" for k in sorted(set(cfg_old) | set(cfg_new)) if cfg_old.get(k) != cfg_new.get(k)]
        raise ValueError(f"{path} holds an oracle run of other settings ({', '.join(differ) or 'no settings recorded'}); "
                         "give another --json, or move the file away to fit again")
    return {d["token"]: OracleResult(**d) for d in old.get("scenes", [])}


def _publish(p: argparse.ArgumentParser) -> None:
    """Rewrite the oracle table of the docs under the working folder from its records (``--publish``)."""
    # deferred: the docs' writer, only for --publish
    from h3o.eval.oracle_report import publish_oracle

    with user_errors(p):
        for path in publish_oracle(Path.cwd()):
            print(f"published: {path}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m h3o.oracle", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(p)
    p.add_argument("--scenes", type=int, default=4, help="validation scenes to fit (the first N)")
    p.add_argument("--steps", type=int, default=300, help="Adam steps per scene")
    p.add_argument("--lr", type=float, default=0.1)
    p.add_argument("--placement", action="store_true", help="place the LiDAR 2D labels in the voxels their points lie in "
                   "instead of fitting a volume (no renderer; --steps and --lr do not apply)")
    p.add_argument("--json", help="write the per-scene results and their mean here (after every scene; resumes from it)")
    p.add_argument("--publish", action="store_true", help="afterwards rewrite the oracle table in docs/SWEEPS.md "
                   "from docs/results/oracle/*.json (h3o.eval.oracle_report); alone, without --conf: only that")
    return p


def main(argv=None) -> int:
    p = build_parser()
    args, dcfg = parse_config_args(p, argv)
    if args.publish and not args.conf:
        _publish(p)
        return 0
    # deferred: torch, the datasets and the renderer, once the arguments are read
    from omegaconf import OmegaConf

    from h3o.config.schema import to_object
    from h3o.core.io import atomic_write_json
    from h3o.data.aux_labels import DEPTH_LABELS, SEMANTIC_LABELS
    from h3o.data.dataset import PreparedDataset
    from h3o.data.prepared import read_meta
    from h3o.eval.oracle import fit_oracle, placement_ceiling, pooled_summary
    from h3o.model.heads import data_label_specs, enabled_heads, label_specs, wants_entry_classes

    cfg = to_object(dcfg)
    with user_errors(p):
        meta = read_meta(cfg.data.root)
        specs = (DEPTH_LABELS, SEMANTIC_LABELS) if args.placement else data_label_specs(label_specs(cfg.model.aux), cfg.model.renderer,
                                                                                                         wants_entry_classes(cfg.model.aux))
        steps, lr = (0, 0.0) if args.placement else (args.steps, args.lr)
        ds = PreparedDataset(cfg.data.root, cfg.data.val_split, None, args.scenes, require_occ=True, labels=specs,
                             neighbours=cfg.data.neighbour_views, drop_dynamic=cfg.data.neighbour_drop_dynamic)
        settings = json.loads(json.dumps({"config": OmegaConf.to_container(dcfg, resolve=True), "steps": steps, "lr": lr,
                                          **({"method": "placement"} if args.placement else {})}))
        done = finished_scenes(args.json, settings)
        beyond = sorted(set(done) - set(ds.tokens))
        if beyond:
            raise ValueError(f"{args.json} holds {len(done)} scenes, more than --scenes {args.scenes} would keep "
                             f"({', '.join(beyond[:3])}...); ask for at least {len(done)} or give another --json")
        results = []
        for i in range(len(ds)):
            token = ds.tokens[i]
            if token in done:
                r = done[token]
                print(f"{r.token}: mIoU {r.miou:.2f}  (from {args.json})", flush=True)
            elif args.placement:
                r = placement_ceiling(ds[i], cfg.model, meta.free_id)
                print(f"{r.token}: mIoU {r.miou:.2f}  (labels placed from {r.rays_per_step:.0f} LiDAR label pixels, "
                      f"{r.neighbour_rays_per_step:.0f} of them from neighbouring poses)", flush=True)
            else:
                _, r = fit_oracle(ds[i], cfg.model, meta.free_id, args.steps, args.lr, cfg.seed)
                print(f"{r.token}: mIoU {r.miou:.2f}  (loss {r.first_loss:.4f} -> {r.last_loss:.4f}, {r.rays_per_step:.0f} rays a step, "
                      f"{r.neighbour_rays_per_step:.0f} of them from neighbouring poses)", flush=True)
            results.append(r)
            if args.json:  # after every scene: a stopped run resumes from here
                atomic_write_json(args.json, {
                    "scenes": [asdict(x) for x in results], "miou_mean": sum(x.miou for x in results) / len(results),
                    "pooled": pooled_summary(results, meta.free_id),
                    "steps": steps, "lr": lr, **({"method": "placement"} if args.placement else {}),
                    "rays_per_sample": 0 if args.placement else cfg.model.renderer.rays_per_sample,
                    "neighbour_views": cfg.data.neighbour_views, "scenes_asked": args.scenes,
                    "command": "python -m h3o.oracle " + " ".join(sys.argv[1:] if argv is None else argv), "settings": settings})
    mean = sum(r.miou for r in results) / len(results)
    pooled = pooled_summary(results, meta.free_id)
    if pooled:
        print(f"pooled over {len(results)} scenes: mIoU {pooled['miou']:.2f}; geometry inside mask_camera IoU {pooled['geo_iou']:.1f} "
              f"(precision {pooled['geo_precision']:.1f}, recall {pooled['geo_recall']:.1f}); class accuracy on the geometric hits "
              f"{pooled['class_acc_hits']:.1f} %")
    if args.placement:
        print(f"placed-label mIoU over {len(results)} scenes: {mean:.2f} (neighbour_views={cfg.data.neighbour_views})")
    else:
        print(f"oracle mIoU over {len(results)} scenes: {mean:.2f} (rays_per_sample={cfg.model.renderer.rays_per_sample}, "
              f"neighbour_views={cfg.data.neighbour_views}, "
              f"heads {list(enabled_heads(cfg.model.aux))})")
    if args.publish:
        _publish(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
