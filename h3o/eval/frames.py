"""Running a trained model on a folder of the user's own frames (``python -m h3o.predict --frames DIR``):
the frames read by ``h3o.data.frames``, resized to the model's input size, predicted as a split is
(``predict_split``), each with the data of its viewer page."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import torch

from h3o.config.dataset_match import check_against_dataset
from h3o.data.frames import FramesDataset, check_camera_count, dataset_image_size, input_size, scan_frames
from h3o.data.prepared import read_meta
from h3o.data.transforms import Transform
from h3o.eval.loading import load_module, predict_split, prepare_for_inference, with_decision
from h3o.lit.checkpoints import read_compatible
from h3o.viz.viewer_scene import ViewerConfig, camera_payload, scene_payload


def frames_dataset(cfg, frames: str | Path) -> FramesDataset:
    """The frames of folder ``frames`` as the model of ``cfg`` takes them (``cfg``: a ``Config``).

    The model's input size is ``data.transform.image_size``, or where that is [0, 0] the image size of the
    dataset it was trained on (``data.root``), whose ``meta.json`` also gives the camera count the calibration
    must have. Raises FileNotFoundError / ``FramesError`` naming the file, camera or frame."""
    folder = scan_frames(frames)
    meta = read_meta(cfg.data.root)
    check_camera_count(folder.cameras, meta.camera_names, f"{Path(cfg.data.root) / 'meta.json'}")
    size = input_size(cfg.data.transform.image_size, dataset_image_size(cfg.data.root, cfg.data.val_split))
    transform = Transform(dataclasses.replace(cfg.data.transform, image_size=list(size)), train=False)
    return FramesDataset(folder, transform, meta)


def frame_page(ds: FramesDataset, index: int, pred: torch.Tensor, source: str, viewer: ViewerConfig | None = None) -> dict:
    """The viewer page's data of frame ``index`` of ``ds``: the prediction ``pred`` (X, Y, Z) without ground
    truth, the frustums and images of the cameras as given (each at its own size)."""
    raw = ds.raw(index)
    cams = []
    for i, cam in enumerate(ds.folder.cameras):
        cams += camera_payload(raw["cam2ego"][i:i + 1], raw["intrinsics"][i:i + 1], cam.image_size, [cam.name],
                               raw["images"][i][None], viewer)
    meta = ds.meta
    return scene_payload(None, pred, class_names=meta.class_names, free_id=meta.free_id, range_min=meta.range_min,
                         voxel_size=meta.voxel_size, token=raw["token"], cameras=cams, source=source, cfg=viewer)


def predict_frames(cfg, ckpt: str | Path, ds: FramesDataset, todo: list[int], device: str = "cpu",
                   precision: str = "32-true") -> Iterator[tuple[int, torch.Tensor]]:
    """Yield (frame index, (X, Y, Z) uint8 class ids) for the frames ``todo`` of ``ds``, by the checkpoint
    ``ckpt`` (checked against ``cfg.model``; ``cfg.model.decision`` decides) under ``precision``."""
    check_against_dataset(cfg)
    module = with_decision(prepare_for_inference(load_module(read_compatible(ckpt, cfg.model))), cfg.model.decision)
    preds = predict_split(module, torch.utils.data.Subset(ds, todo), device=device, precision=precision)
    for i, s in zip(todo, preds):
        yield i, s["pred"]
