"""The trivial height-only baseline: one class per z layer, predicted everywhere at that height.

Rule: start from the majority GT class of each layer (inside ``mask_camera``, 255 ignored; free for a
layer with no labelled voxel), then coordinate ascent on the *training-set Occ3D mIoU*: for each layer
in turn, try every class and keep the one that raises the mIoU most, until a full pass changes nothing.
Because a constant-per-layer prediction adds that layer's GT histogram to one column of the confusion
matrix, the mIoU of any assignment is computed exactly from the (Z, C) per-layer histograms, with no
pass over the voxels. The result is a local optimum over single-layer changes and never worse than the
majority rule (which optimises per-voxel accuracy, not mIoU: it would predict free or road everywhere).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch
from torch import Tensor

from h3o.data.classes import IGNORE_INDEX
from h3o.metrics.occ3d import iou_from_confusion


def layer_histograms(samples: Iterable, num_classes: int = 18) -> Tensor:
    """(Z, num_classes) int64 counts of GT classes per z layer over ``(gt, mask_camera)`` pairs.

    Each ``gt`` is an (X, Y, Z) integer grid (array or tensor), ``mask_camera`` (X, Y, Z) bool or None.
    """
    hist = None
    for gt, mask in samples:
        gt = torch.as_tensor(np.asarray(gt)).long()
        valid = gt != IGNORE_INDEX
        if mask is not None:
            valid &= torch.as_tensor(np.asarray(mask)).bool()
        Z = gt.shape[-1]
        if hist is None:
            hist = torch.zeros(Z, num_classes, dtype=torch.long)
        elif hist.shape[0] != Z:
            raise ValueError(f"layer_histograms: grids with {hist.shape[0]} and {Z} layers")
        z = torch.arange(Z).expand_as(gt)
        idx = z[valid] * num_classes + gt[valid]
        if idx.numel() and (gt[valid].max() >= num_classes or gt[valid].min() < 0):
            raise ValueError(f"layer_histograms: GT labels must be in [0, {num_classes})")
        hist += torch.bincount(idx, minlength=Z * num_classes).reshape(Z, num_classes)
    if hist is None:
        raise ValueError("layer_histograms: no training samples")
    return hist


def baseline_miou(hist: Tensor, layer_classes, free_id: int = 17) -> float:
    """Occ3D mIoU (fraction, NaN if no class occurs) of predicting ``layer_classes[z]`` on every layer z."""
    C = hist.shape[1]
    # conf[g, c] sums hist[z, g] over the layers z predicted as c: one product with the one-hot of the
    # layer classes (integer counts, exact in float64)
    pred = torch.nn.functional.one_hot(torch.as_tensor(layer_classes, dtype=torch.long), C).double()
    conf = hist.double().T @ pred
    iou = iou_from_confusion(conf)
    keep = [c for c in range(C) if c != free_id]
    return float(iou[keep].nanmean())


def height_baseline(samples: Iterable, num_classes: int = 18, free_id: int = 17, max_rounds: int = 20) -> Tensor:
    """(Z,) int64 class per layer (see the module docstring) from training ``(gt, mask_camera)`` pairs."""
    hist = layer_histograms(samples, num_classes)
    return height_baseline_from_histograms(hist, free_id, max_rounds)


def height_baseline_from_histograms(hist: Tensor, free_id: int = 17, max_rounds: int = 20) -> Tensor:
    """The same rule from precomputed (Z, C) layer histograms."""
    Z, C = hist.shape
    classes = hist.argmax(1)
    classes[hist.sum(1) == 0] = free_id

    def score(cls) -> float:
        m = baseline_miou(hist, cls, free_id)
        return -1.0 if np.isnan(m) else m

    best = score(classes)
    for _ in range(max_rounds):
        changed = False
        for z in range(Z):
            for c in range(C):
                if c == classes[z]:
                    continue
                trial = classes.clone()
                trial[z] = c
                s = score(trial)
                if s > best + 1e-12:
                    best, classes, changed = s, trial, True
        if not changed:
            break
    return classes


def expand_baseline(layer_classes: Tensor, shape) -> Tensor:
    """(X, Y, Z) int64 prediction with ``layer_classes[z]`` at every voxel of layer z."""
    X, Y, Z = shape
    layer_classes = torch.as_tensor(layer_classes).long()
    if layer_classes.shape != (Z,):
        raise ValueError(f"expand_baseline: need {Z} layer classes, got {tuple(layer_classes.shape)}")
    return layer_classes.view(1, 1, Z).expand(X, Y, Z).clone()
