"""Where the viewer's samples come from (``python -m h3o.view``): a trained checkpoint run on a split of
its dataset, or a folder of Occ3D-format predictions beside a ground-truth folder (anyone's submission
files). Each source yields ``h3o.viz.viewer_scene.scene_payload`` dicts, one per sample.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import torch

from h3o.config.dataset_match import check_against_dataset
from h3o.core.io import load_npz
from h3o.data.prepared import load_raw_sample, read_meta
from h3o.data.rig import nuscenes_rig
from h3o.eval.loading import dataset_for, load_module, predict_split, prepare_for_inference, with_decision
from h3o.lit.checkpoints import read_compatible
from h3o.metrics.ground_truth import read_ground_truth
from h3o.metrics.saved import GT_KEYS, EvaluationInputError, scan_pred_dir
from h3o.viz.viewer_scene import ViewerConfig, camera_payload, scene_payload


def pick(tokens: list[str], wanted: list[str] | None, limit: int, where: str) -> list[int]:
    """Indices into ``tokens`` of the ``wanted`` ones (in the order given), else of the first ``limit``.

    Raises ValueError naming the wanted tokens that ``where`` (a split, a folder) does not hold.
    """
    if wanted:
        at = {t: i for i, t in enumerate(tokens)}
        missing = [t for t in wanted if t not in at]
        if missing:
            raise ValueError(f"{where} has no sample {', '.join(missing)} (it has {len(tokens)}, e.g. {', '.join(tokens[:3])})")
        return [at[t] for t in wanted]
    if limit < 1:
        raise ValueError(f"the number of samples to view must be >= 1, got {limit}")
    return list(range(min(limit, len(tokens))))


def checkpoint_payloads(cfg, ckpt, *, split: str | None = None, tokens: list[str] | None = None, limit: int = 1,
                        device: str = "cpu", precision: str = "32-true", images: bool = True,
                        viewer: ViewerConfig | None = None) -> Iterator[dict]:
    """Run the checkpoint on samples of ``split`` (default ``cfg.data.val_split``) and yield their pages' data.

    Args:
        cfg: the run's ``h3o.config.schema.Config`` (its data and model settings; ``model.decision`` applies).
        tokens: the samples to show, else the first ``limit`` of the split.
        precision: a resolved Lightning precision (``h3o.core.hardware.resolve_and_report``).
        images: embed the camera images (scaled down, JPEG) on the frustums.
    """
    check_against_dataset(cfg)
    module = with_decision(prepare_for_inference(load_module(read_compatible(ckpt, cfg.model))), cfg.model.decision)
    ds = dataset_for(cfg.data, split)
    idx = pick(ds.tokens, tokens, limit, f"split '{ds.split}' of {cfg.data.root}")
    meta = ds.meta
    preds = predict_split(module, torch.utils.data.Subset(ds, idx), device=device, precision=precision)
    for i, s in zip(idx, preds):
        raw = ds.raw(i)  # cameras as stored: full-size images, their own intrinsics
        cams = camera_payload(raw["cam2ego"], raw["intrinsics"], raw["images"].shape[1:3], meta.camera_names,
                              raw["images"] if images else None, viewer)
        yield scene_payload(s["gt"], s["pred"], class_names=meta.class_names, free_id=meta.free_id, range_min=meta.range_min,
                            voxel_size=meta.voxel_size, token=s["token"], mask=s["mask_camera"], cameras=cams,
                            source=f"prediction of {ckpt} on split '{ds.split}' of {cfg.data.root}", cfg=viewer)


def folder_payloads(pred_dir, gt_dir, *, tokens: list[str] | None = None, limit: int = 1, data_root=None,
                    range_min=None, range_max=None, voxel_size: float | None = None, images: bool = True,
                    viewer: ViewerConfig | None = None) -> Iterator[dict]:
    """Yield the pages' data of saved predictions: ``pred_dir/<token>.npz`` (``semantics`` or ``arr_0``)
    against the ground truth ``gt_dir`` (a prepared dataset, or ``gt_dir/**/<token>/labels.npz`` with
    ``semantics``, ``mask_camera``), as ``h3o.evaluate --pred-dir`` reads them (``h3o.metrics.ground_truth``).

    Args:
        tokens: the samples to show, else the first ``limit`` prediction tokens (sorted).
        data_root: a prepared dataset holding these samples: its grid, classes, cameras and images are
            used (``gt_dir`` itself where it is one). Without one the grid is Occ3D-nuScenes' (or the given
            ``range_min``, ``range_max``, ``voxel_size``), the classes Occ3D's and the frustums those of the
            nominal nuScenes rig.
    """
    gt_dir = Path(gt_dir)
    if data_root is None and (gt_dir / "meta.json").is_file():
        data_root = gt_dir
    meta = read_meta(data_root) if data_root is not None else None
    if meta is not None and (range_min, range_max, voxel_size) != (None, None, None):
        raise EvaluationInputError(f"--range-min, --range-max and --voxel-size are for an Occ3D folder; {data_root}/meta.json gives the grid")
    gt = read_ground_truth(gt_dir, range_min, range_max, voxel_size)
    if meta is not None and gt.prepared_root is None:  # a folder of a prepared dataset's labels: that dataset's grid and classes
        gt.class_names, gt.free_id = list(meta.class_names), meta.free_id
        gt.range_min, gt.range_max, gt.voxel_size = list(meta.range_min), list(meta.range_max), meta.voxel_size
    names, free_id = gt.class_names, gt.free_id
    all_preds = sorted(p.stem for p in Path(pred_dir).glob("*.npz"))
    wanted = [all_preds[i] for i in pick(all_preds, tokens, limit, f"prediction folder {pred_dir}")] if all_preds else []
    pairs = {tok: (p, key, g) for tok, p, key, g in scan_pred_dir(pred_dir, gt, wanted or None)[0]}
    rig = None if meta else nuscenes_rig()
    for tok in wanted:
        pred_path, key, gt_path = pairs[tok]
        pred = load_npz(pred_path, [key])[key]
        gt_arrays = load_npz(gt_path, list(GT_KEYS))
        if pred.size and (pred.min() < 0 or pred.max() >= len(names)):
            raise EvaluationInputError(f"{pred_path}: labels must be in [0, {len(names)}), got [{pred.min()}, {pred.max()}]")
        if meta:
            raw = load_raw_sample(data_root, tok, meta, labels=[])
            cams = camera_payload(raw["cam2ego"], raw["intrinsics"], raw["images"].shape[1:3], meta.camera_names,
                                  raw["images"] if images else None, viewer)
            frustums = f"cameras of {data_root}"
        else:
            cams = camera_payload(rig.cam2ego, rig.cam2img, rig.image_size, rig.camera_names, None, viewer)
            frustums = "frustums of the nominal nuScenes rig"
        yield scene_payload(gt_arrays["semantics"], pred, class_names=names, free_id=free_id, range_min=gt.range_min,
                            voxel_size=gt.voxel_size, token=tok, mask=gt_arrays["mask_camera"].astype(bool), cameras=cams,
                            source=f"prediction {pred_path}; ground truth {gt_path}; {frustums}", cfg=viewer)
