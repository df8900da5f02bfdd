"""SemanticKITTI semantic scene completion: SSC mIoU and completion IoU / precision / recall.

As the semantic-kitti-api (``evaluate_completion.py``) defines them: voxels labelled 255 or flagged in
the ``.invalid`` mask are ignored; SSC mIoU is over classes 1..19 (0 = empty is not a semantic class);
completion treats all non-empty classes as one "occupied" class against empty.

Absent classes: a class with no GT and no predicted voxel (0/0) has IoU NaN in ``per_class_iou``. The
semantic-kitti-api divides by ``union + 1e-15`` and so counts such a class as 0 in its mean; ``miou``
follows it (absent = 0) so numbers match the official tables, and ``miou_present`` is the nan-mean over
the classes that occur (Occ3D's convention). Over a full split every class occurs and both agree.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric

from h3o.data.classes import IGNORE_INDEX
from h3o.metrics.occ3d import check_label_grids, confusion_matrix, iou_from_confusion


def completion_from_confusion(confmat: Tensor, empty_id: int = 0) -> dict[str, Tensor]:
    """Binary occupied-vs-empty IoU, precision, recall (float64; NaN when undefined) from ``C[true, pred]``."""
    cm = confmat.double()
    total = cm.sum()
    gt_empty = cm[empty_id].sum()
    pred_empty = cm[:, empty_id].sum()
    tn = cm[empty_id, empty_id]
    tp = total - gt_empty - pred_empty + tn
    fp = gt_empty - tn  # GT empty, predicted occupied
    fn = pred_empty - tn  # GT occupied, predicted empty
    nan = torch.tensor(float("nan"), dtype=torch.float64)

    def ratio(a, b):
        return a / b if b > 0 else nan

    return {"iou": ratio(tp, tp + fp + fn), "precision": ratio(tp, tp + fp), "recall": ratio(tp, tp + fn)}


class SSCMetric(Metric):
    """SemanticKITTI SSC metrics over the valid voxels (not 255, not ``invalid``).

    ``compute()`` returns a dict (float64 tensors, fractions in [0, 1]):
        ``per_class_iou`` (num_classes - 1,) for classes 1..19 (NaN if absent from pred and GT),
        ``miou`` (absent classes count 0, as the semantic-kitti-api), ``miou_present`` (nan-mean),
        ``completion_iou``, ``completion_precision``, ``completion_recall``, and ``confusion``.
    """

    full_state_update = False
    higher_is_better = True
    is_differentiable = False

    def __init__(self, num_classes: int = 20, empty_id: int = 0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.num_classes = num_classes
        self.empty_id = empty_id
        self.add_state(
            "confusion", torch.zeros(num_classes, num_classes, dtype=torch.long), dist_reduce_fx="sum"
        )

    def update(self, pred: Tensor, target: Tensor, invalid: Tensor | None = None) -> None:
        """pred, target: (B, X, Y, Z) integer labels (target 255 = ignored); invalid: (B, X, Y, Z) bool or None."""
        check_label_grids(pred, target, invalid, "SSCMetric")
        valid = target != IGNORE_INDEX
        if invalid is not None:
            valid &= ~invalid.bool()
        self.confusion += confusion_matrix(pred, target, self.num_classes, valid).to(self.confusion.device)

    def compute(self) -> dict[str, Tensor]:
        iou = iou_from_confusion(self.confusion)
        keep = [c for c in range(self.num_classes) if c != self.empty_id]
        per_class = iou[keep]
        comp = completion_from_confusion(self.confusion, self.empty_id)
        return {
            "per_class_iou": per_class,
            "miou": per_class.nan_to_num(0.0).mean(),
            "miou_present": per_class.nanmean(),
            "completion_iou": comp["iou"],
            "completion_precision": comp["precision"],
            "completion_recall": comp["recall"],
            "confusion": self.confusion.clone(),
        }
