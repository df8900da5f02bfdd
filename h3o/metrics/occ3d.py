"""Occ3D-nuScenes semantic occupancy mIoU (the official confusion-matrix definition).

One confusion matrix over *all* classes including free, restricted to ``mask_camera`` and summed over
the dataset; IoU per class from it; mIoU = nan-mean over the non-free classes. Free predictions still
count as false negatives of the true class (and free GT as false positives of the predicted class),
and a class absent from both prediction and ground truth (IoU 0/0) is left out of the mean rather than
counted as 0.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric

from h3o.data.classes import IGNORE_INDEX
from h3o.metrics.iou import iou_from_counts


def check_label_grids(pred: Tensor, target: Tensor, mask: Tensor | None, name: str) -> None:
    """One-line guards shared by the voxel metrics: same shape, integer labels, boolean mask."""
    if pred.shape != target.shape or pred.dim() < 3:
        raise ValueError(
            f"{name}: pred and target must both be (B, X, Y, Z) (or (X, Y, Z)), got "
            f"{tuple(pred.shape)} and {tuple(target.shape)}"
        )
    if pred.is_floating_point() or target.is_floating_point():
        raise ValueError(f"{name}: labels must be integer tensors, got {pred.dtype} and {target.dtype}")
    if mask is not None and mask.shape != pred.shape:
        raise ValueError(f"{name}: mask must be {tuple(pred.shape)}, got {tuple(mask.shape)}")


def confusion_matrix(
    pred: Tensor, target: Tensor, num_classes: int, valid: Tensor | None = None
) -> Tensor:
    """Confusion matrix ``C[true, predicted]`` (num_classes, num_classes) int64 of the valid voxels.

    Args:
        pred, target: (...) integer labels; target values outside [0, num_classes) must be masked out
            by ``valid`` (they raise otherwise), predictions must all be in [0, num_classes).
        valid: (...) bool, or None for all voxels.
    """
    pred = pred.reshape(-1)
    target = target.reshape(-1)
    if valid is not None:
        valid = valid.reshape(-1).bool()
        pred, target = pred[valid], target[valid]
    if pred.numel():
        lo, hi = torch.aminmax(pred)
        if lo < 0 or hi >= num_classes:
            raise ValueError(f"predicted labels must be in [0, {num_classes}), got [{int(lo)}, {int(hi)}]")
        lo, hi = torch.aminmax(target)
        if lo < 0 or hi >= num_classes:
            raise ValueError(
                f"target labels must be in [0, {num_classes}) (or {IGNORE_INDEX} = ignored), got "
                f"[{int(lo)}, {int(hi)}]"
            )
    idx = target.long() * num_classes + pred.long()
    return torch.bincount(idx, minlength=num_classes * num_classes).reshape(num_classes, num_classes)


def iou_from_confusion(confmat: Tensor) -> Tensor:
    """Per-class IoU (C,) float64 = TP / (TP + FP + FN); NaN where a class is in neither pred nor GT."""
    return iou_from_counts(confmat.diagonal(), confmat.sum(1), confmat.sum(0))


class ConfusionMIoU(Metric):
    """A summed ``confusion`` state (num_classes, num_classes) int64, rows = label, columns = prediction,
    and the per-class IoU of the non-free classes from it; subclasses define ``update``."""

    full_state_update = False
    is_differentiable = False

    def __init__(self, num_classes: int = 18, free_id: int = 17, **kwargs) -> None:
        super().__init__(**kwargs)
        if not 0 <= free_id < num_classes:
            raise ValueError(f"free_id {free_id} not in [0, {num_classes})")
        self.num_classes = num_classes
        self.free_id = free_id
        self.add_state("confusion", torch.zeros(num_classes, num_classes, dtype=torch.long), dist_reduce_fx="sum")

    def per_class_iou(self) -> Tensor:
        """(num_classes - 1,) float64 IoU of every non-free class, NaN for a class absent from both."""
        iou = iou_from_confusion(self.confusion)
        return iou[[c for c in range(self.num_classes) if c != self.free_id]]


class Occ3DMIoU(ConfusionMIoU):
    """Occ3D mIoU over the voxels inside ``mask_camera``.

    ``compute()`` returns a dict:
        ``per_class_iou``: (num_classes - 1,) float64 IoU of every non-free class in [0, 1], NaN for a
        class absent from prediction and GT; ``miou``: nan-mean of it (NaN if every class is absent);
        ``confusion``: (num_classes, num_classes) int64, rows = GT, columns = prediction, free included.
    """

    higher_is_better = True

    def update(self, pred: Tensor, target: Tensor, mask: Tensor | None = None) -> None:
        """pred, target: (B, X, Y, Z) integer labels; mask: (B, X, Y, Z) bool (``mask_camera``) or None.

        GT voxels labelled 255 are ignored as well.
        """
        check_label_grids(pred, target, mask, "Occ3DMIoU")
        valid = target != IGNORE_INDEX
        if mask is not None:
            valid &= mask.bool()
        self.confusion += confusion_matrix(pred, target, self.num_classes, valid).to(self.confusion.device)

    def compute(self) -> dict[str, Tensor]:
        per_class = self.per_class_iou()
        return {"per_class_iou": per_class, "miou": per_class.nanmean(), "confusion": self.confusion.clone()}


def geometry_scores(confmat: Tensor, free_id: int) -> dict[str, float]:
    """Occupied-versus-free geometry and class-on-geometry scores of a confusion matrix ``C[true, predicted]``
    (K, K) (e.g. ``Occ3DMIoU``'s over the voxels inside mask_camera), in percent:

    - ``geo_iou``, ``geo_precision``, ``geo_recall``: of the binary occupancy (any class but ``free_id``),
      ``TP / (TP + FP + FN)``, ``TP / predicted occupied``, ``TP / true occupied``;
    - ``class_acc_hits``: of the geometric hits (true and predicted occupied), the share given the true class.

    A score whose denominator is 0 is NaN. mIoU mixes the two: a volume with every surface voxel found but
    half of them of the wrong class and one with half the surface found and every class right can score alike.
    """
    c = confmat.double()
    occ = torch.ones(c.shape[0], dtype=torch.bool, device=c.device)
    occ[free_id] = False
    tp = c[occ][:, occ].sum()
    pred, true = c[:, occ].sum(), c[occ].sum()
    right = c.diagonal()[occ].sum()

    def pct(num, den):
        return float(num / den * 100.0) if den > 0 else float("nan")

    return {"geo_iou": pct(tp, pred + true - tp), "geo_precision": pct(tp, pred), "geo_recall": pct(tp, true),
            "class_acc_hits": pct(right, tp)}


def pooled_miou(confmats, free_id: int) -> float:
    """mIoU (percent) of the summed confusion matrices ``[(K, K), ...]`` (rows true, columns predicted), over the
    classes but ``free_id`` as ``Occ3DMIoU``: one score over every voxel of every scene, where the mean of the
    scenes' mIoUs weights a class seen in a few voxels of one scene like a whole scene's road."""
    total = torch.stack([torch.as_tensor(c, dtype=torch.long) for c in confmats]).sum(0)
    iou = iou_from_confusion(total)
    return float(iou[[c for c in range(iou.numel()) if c != free_id]].nanmean() * 100.0)
