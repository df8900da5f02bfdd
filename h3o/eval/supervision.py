"""What the rendered supervision can reach on a prepared dataset, counted per sample with the renderer's
own rules: the labelled pixels of each 2D label source, the sky and beyond-grid (free-space) rays, the
dense pixels the beyond-grid rule keeps, and how much of the ground the LiDAR surface covers (the
surface ``model.aux.depth.target: voxel_entry`` walks to). On the synthetic benchmark it also scores the
rule against the generator's exact depth of every pixel. Used by ``python -m h3o.diagnostics --supervision``."""

from __future__ import annotations

import numpy as np
import torch

from h3o.core.geometry import pixel_rays
from h3o.data.aux_labels import DENSE_SEMANTIC_LABELS, DEPTH_LABELS, NORMAL_LABELS, SEMANTIC_LABELS
from h3o.data.contract import collate
from h3o.data.dataset import PreparedDataset
from h3o.model.raymarch import ray_box_intersect
from h3o.model.rays import kept_pixel_mask, lidar_surface

DRIVEABLE = 11
"""Occ3D-nuScenes' driveable_surface (the synthetic benchmark's classes are Occ3D's)."""


def sample_supervision(sample: dict, range_min, range_max, voxel_size: float, closing: int, near: float = 0.05,
                       true_depth: np.ndarray | None = None) -> dict[str, float]:
    """Counts of one collated sample (batch of 1): see the module docstring. ``true_depth`` (N, h, w):
    the exact camera-z depth of every pixel's surface (inf = sky), when known."""
    depth = sample["depth"]
    has_dense = DENSE_SEMANTIC_LABELS.key in sample
    n_pix = depth.numel()
    out = {"pixels": n_pix, "lidar": int((depth > 0).sum()), "sky": int((depth < 0).sum())}
    origins, dirs = pixel_rays(sample["cam2ego"][0], sample["label_intrinsics"][0], depth.shape[-2:])
    _, t_far = ray_box_intersect(origins.reshape(-1, 3), dirs.reshape(-1, 3), range_min, range_max, near)
    t_far = t_far.view(depth.shape)
    out["lidar_beyond_grid"] = int(((depth > 0) & (depth > t_far)).sum())
    surface = lidar_surface(sample, range_min, range_max, voxel_size, closing)
    kept = kept_pixel_mask(sample, range_min, range_max, near, surface)
    if has_dense:
        dense = DENSE_SEMANTIC_LABELS.labelled(sample[DENSE_SEMANTIC_LABELS.key])
        dense_only = dense & (depth == 0)
        out |= {"dense": int(dense.sum()), "dense_only": int(dense_only.sum()), "dense_only_kept": int((dense_only & kept).sum())}
        if true_depth is not None:
            inside = torch.as_tensor(true_depth).view(depth.shape) <= t_far
            out |= {"dense_only_inside": int((dense_only & inside).sum()),
                    "dense_only_kept_inside": int((dense_only & kept & inside).sum())}
    if "occ" in sample and sample.get("mask_camera") is not None:
        road = (sample["occ"] == DRIVEABLE) & sample["mask_camera"].bool()
        out |= {"road_voxels": int(road.sum()), "road_voxels_on_surface": int((road & surface).sum())}
    return out


def dataset_supervision(root: str, split: str, limit: int, range_min, range_max, voxel_size: float, closing: int,
                        truth=None) -> dict[str, float]:
    """Sums of ``sample_supervision`` over the first ``limit`` samples of a split; ``truth(index)`` gives a
    sample's exact per-pixel depth (the synthetic generator's), or None."""
    labels = (DEPTH_LABELS, SEMANTIC_LABELS, NORMAL_LABELS, DENSE_SEMANTIC_LABELS)
    ds = PreparedDataset(root, split, None, limit, labels=labels)
    total: dict[str, float] = {}
    for i in range(len(ds)):
        s = collate([ds[i]])
        for k, v in sample_supervision(s, range_min, range_max, voxel_size, closing, true_depth=None if truth is None else truth(i)).items():
            total[k] = total.get(k, 0) + v
    total["samples"] = len(ds)
    return total
