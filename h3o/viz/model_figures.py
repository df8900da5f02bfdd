"""Pictures of a trained H3OModule on samples: run the model (occupancy and, with a renderer, the
rendered 2D maps) and draw every ``h3o.viz.figures`` figure of the result (``python -m h3o.evaluate --viz N``,
the notebooks). ``h3o.viz.figures`` only draws arrays; this module runs the model."""

from __future__ import annotations

from pathlib import Path

import torch

from h3o.data.classes import OCC3D_CLASSES
from h3o.viz.figures import (
    plot_bev,
    plot_camera_overlay,
    plot_iou_bars,
    plot_rendered_maps,
    plot_voxels_3d,
    project_occupancy,
    rendered_to_maps,
    save_png,
)


@torch.no_grad()
def predict_and_render(module, sample: dict) -> dict:
    """Run a trained H3OModule on one contract sample.

    Returns:
        ``pred`` (X, Y, Z) int64 ids and, when the module has a renderer and the sample 2D labels,
        ``maps`` (see ``rendered_to_maps``) rendered at the label resolution.
    """
    module = module.eval()
    dev = next(module.parameters()).device
    images, K, c2e = (sample[k][None].to(dev) for k in ("images", "intrinsics", "cam2ego"))
    feats, logits = module.net.features(images, K, c2e)
    out = {"pred": module.predict_labels(feats, logits)[0].cpu()}
    if module.renderer is not None and "label_intrinsics" in sample:
        specs = head_label_specs(module)
        present = [sample[s.key] for s in specs if s.key in sample]
        if not present:
            raise ValueError(f"sample {sample.get('token')}: none of the heads' labels {[s.key for s in specs]} to render at")
        h, w = present[0].shape[-2:]
        rendered = module.renderer.render_maps(feats, c2e, sample["label_intrinsics"][None].to(dev), (h, w), logits, module.class_weights)
        keys = {name: head.label_key for name, head in module.renderer.heads.items()}
        out["maps"] = rendered_to_maps({keys[k]: v[0].cpu() for k, v in rendered.items()}, specs)
    return out


def head_label_specs(module) -> list:
    """The ``LabelSpec`` of each auxiliary head of an H3OModule, in the renderer's order."""
    return module.label_specs()


def visualise_sample(module, sample: dict, out_dir, class_names=OCC3D_CLASSES, camera_names=None, free_id: int | None = None) -> list[Path]:
    """Write every picture of one sample under ``out_dir`` as ``<token>_{bev,voxels_gt,voxels_pred,cameras,rendered}.png``."""
    g = module.model_cfg.grid
    free_id = module.free_id if free_id is None else free_id
    res = predict_and_render(module, sample)
    pred, gt, mask = res["pred"], sample["occ"], sample.get("mask_camera")
    tok, out = sample["token"], Path(out_dir)
    paths = [save_png(plot_bev(gt, pred, free_id, class_names, mask), out / f"{tok}_bev.png")]
    for which, occ in (("gt", gt), ("pred", pred)):
        fig = plot_voxels_3d(occ, free_id, class_names, g.range_min, g.voxel_size, mask, title=f"{tok} {which}")
        paths.append(save_png(fig, out / f"{tok}_voxels_{which}.png"))
    H, W = sample["images"].shape[-2:]
    proj = project_occupancy(pred, sample["cam2ego"], sample["intrinsics"], (H, W), g.range_min, g.voxel_size, free_id)
    paths.append(save_png(plot_camera_overlay(sample["images"], proj, class_names, camera_names), out / f"{tok}_cameras.png"))
    if "maps" in res:
        fig = plot_rendered_maps(res["maps"], sample, class_names, specs=head_label_specs(module))
        paths.append(save_png(fig, out / f"{tok}_rendered.png"))
    return paths


def visualise_dataset(module, dataset, n: int, out_dir, results: dict | None = None) -> list[Path]:
    """Pictures of the first ``n`` samples of ``dataset`` (a PreparedDataset) and, given evaluation
    ``results``, ``per_class_iou.png`` (with the height baseline when present)."""
    names = dataset.meta.class_names
    cams = list(dataset.meta.camera_names)
    paths = []
    for i in range(min(n, len(dataset))):
        paths += visualise_sample(module, dataset[i], out_dir, names, cams, dataset.meta.free_id)
    if results is not None:
        base = results.get("baseline")
        fig = plot_iou_bars(results["per_class_iou"], f"per-class IoU, mIoU {results['miou']:.2f}",
                            base["per_class_iou"] if base else None, ("model", "height baseline"), names)
        paths.append(save_png(fig, Path(out_dir) / "per_class_iou.png"))
    return paths
