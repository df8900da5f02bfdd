"""IoU from counts, the one formula behind every IoU-type metric of h3o (Occ3D, SSC, RayIoU, baseline)."""

from __future__ import annotations

import torch
from torch import Tensor


def iou_from_counts(tp: Tensor, gt: Tensor, pred: Tensor) -> Tensor:
    """IoU = tp / (gt + pred - tp) in float64, NaN where the union is 0 (class in neither GT nor prediction).

    Args:
        tp, gt, pred: broadcastable counts (true positives, GT total, predicted total) of any shape.
    Returns:
        float64 tensor of the broadcast shape, values in [0, 1] or NaN.
    """
    tp, gt, pred = tp.double(), gt.double(), pred.double()
    union = gt + pred - tp
    return torch.where(union > 0, tp / union.clamp(min=1), torch.full_like(union, float("nan")))
