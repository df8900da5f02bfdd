"""Loss functions of H3O, each a plain function on tensors."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from h3o.data.classes import IGNORE_INDEX


def occupancy_ce(logits: Tensor, target: Tensor, mask: Tensor | None = None, class_weights: Tensor | None = None) -> Tensor:
    """Voxel cross-entropy.

    Args:
        logits: (B, K, X, Y, Z); target: (B, X, Y, Z) int64 (255 = ignore);
        mask: optional (B, X, Y, Z) bool, voxels that count (e.g. mask_camera);
        class_weights: optional (K,).
    Returns:
        scalar (class-weighted) mean over the counted voxels of the whole batch, so a sample without
        3D labels (target all 255, mask empty) adds nothing to it nor to its normaliser; 0 with a zero
        gradient if no voxel counts.
    """
    if mask is not None:
        target = torch.where(mask, target, torch.full_like(target, IGNORE_INDEX))
    if not (target != IGNORE_INDEX).any():
        return logits.sum() * 0.0
    return F.cross_entropy(logits, target, weight=class_weights, ignore_index=IGNORE_INDEX)


def depth_l1(pred: Tensor, target: Tensor, valid: Tensor, weight: Tensor | None = None) -> Tensor:
    """Mean absolute depth error over valid rays: pred, target (R,), valid (R,) bool; with ``weight`` (R,)
    the weighted mean (each ray's error counts ``weight`` times)."""
    if not valid.any():
        return pred.sum() * 0.0
    err = (pred[valid] - target[valid]).abs()
    if weight is None:
        return err.mean()
    w = weight[valid].to(err.dtype)
    return (w * err).sum() / w.sum().clamp_min(1e-12)


def semantic_ce(logits: Tensor, target: Tensor, class_weights: Tensor | None = None, weight: Tensor | None = None) -> Tensor:
    """2D semantic cross-entropy over labelled rays: logits (R, K), target (R,) with 255 = no label;
    optional class_weights (K,) (then the weighted mean, normalised by the labelled rays' weights) and
    per-ray ``weight`` (R,) (each ray's term counts that many times, in the sum and in the normaliser)."""
    if not (target != IGNORE_INDEX).any():
        return logits.sum() * 0.0
    w = None if class_weights is None else class_weights.to(logits.dtype)
    if weight is None:
        return F.cross_entropy(logits, target, weight=w, ignore_index=IGNORE_INDEX)
    labelled = target != IGNORE_INDEX
    per_ray = F.cross_entropy(logits, target, weight=w, ignore_index=IGNORE_INDEX, reduction="none")
    norm = weight.to(logits.dtype) * labelled.to(logits.dtype)
    if w is not None:
        norm = norm * w[target.clamp_max(logits.shape[1] - 1)]
    return (per_ray * weight.to(logits.dtype)).sum() / norm.sum().clamp_min(1e-12)


def normal_loss(pred: Tensor, target: Tensor, valid: Tensor, angular_weight: float = 1.0, l1_weight: float = 1.0,
                weight: Tensor | None = None) -> Tensor:
    """MonoSDF-style normal loss: ``l1_weight * |n - n*|_1 + angular_weight * (1 - <n, n*>)``, the mean over
    valid rays (weighted by ``weight`` (R,) when given).

    Args:
        pred, target: (R, 3) unit normals; valid: (R,) bool.
    """
    if not valid.any():
        return pred.sum() * 0.0
    p, t = pred[valid], target[valid]
    per_ray = l1_weight * (p - t).abs().sum(dim=-1) + angular_weight * (1.0 - (p * t).sum(dim=-1))
    if weight is None:
        return per_ray.mean()
    w = weight[valid].to(per_ray.dtype)
    return (w * per_ray).sum() / w.sum().clamp_min(1e-12)


def lovasz_grad(gt_sorted: Tensor) -> Tensor:
    """Gradient of the Lovasz extension of the Jaccard loss w.r.t. errors sorted in decreasing order.

    Args:
        gt_sorted: (P, ...) float, 1 where the sorted element belongs to the class (sorted along dim 0;
            trailing dims are independent classes).
    Returns:
        (P, ...) with ``sum(grad * errors_sorted, 0)`` the Lovasz extension (Berman et al., CVPR 2018).
    """
    gts = gt_sorted.sum(0, keepdim=True)
    intersection = gts - gt_sorted.cumsum(0)
    union = gts + (1.0 - gt_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    return torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])


def lovasz_softmax(logits: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Lovasz-softmax loss (a convex surrogate of 1 - IoU), averaged over the classes present.

    For hard one-hot probabilities it equals ``mean_c (1 - IoU_c)`` over the classes present in
    the target (the test checks it): it optimises the mIoU the benchmark reports and weights every
    present class equally whatever its voxel count (small objects).

    Args:
        logits: (B, K, X, Y, Z); target: (B, X, Y, Z) int64 (255 = ignore); mask: optional
            (B, X, Y, Z) bool of the voxels that count.
    Returns:
        scalar (fp32), 0 with a zero gradient when no voxel counts.
    """
    valid = target != IGNORE_INDEX
    if mask is not None:
        valid = valid & mask
    if not valid.any():
        return logits.sum() * 0.0
    labels = target[valid]
    present = torch.bincount(labels, minlength=logits.shape[1]).nonzero().squeeze(1)  # (Kp,)
    probs = logits.float().movedim(1, -1)[valid].softmax(dim=-1)[:, present].T  # (Kp, P)
    fg = (labels[None, :] == present[:, None]).float()
    errors = (fg - probs).abs()
    perm = descending_order(errors.detach())
    grad = lovasz_grad(fg.gather(1, perm).T).T
    return (errors.gather(1, perm) * grad).sum(1).mean()


def descending_order(values: Tensor, bits: int = 24) -> Tensor:
    """Per row, the indices that sort ``values`` (R, N) in decreasing order, for values in [0, 1] (others are
    clamped to it, NaN counts as 1): the values are quantised to ``bits`` bits, so values closer than
    2^-bits may come in either order, which moves the Lovasz extension by less than that (24 bits: float32's
    resolution near 1). One stable sort of int64 keys (row, quantised value) over the flattened rows: on
    CPU PyTorch sorts those with a radix sort, about 3x faster than a float sort along the rows
    (Lovasz-softmax of the demo: 18 x 40k voxels)."""
    if values.dim() != 2:
        raise ValueError(f"descending_order: expected (R, N) values, got shape {tuple(values.shape)}")
    R, N = values.shape
    if not 1 <= bits or bits + 2 + max(R, 1).bit_length() > 63:
        raise ValueError(f"descending_order: {bits} bits and {R} rows do not fit an int64 key")
    scale = float(1 << bits)
    v = torch.nan_to_num(values.float(), nan=1.0).clamp(0.0, 1.0)
    q = (v * scale).round().to(torch.int64)
    rows = torch.arange(R, device=values.device, dtype=torch.int64)[:, None]
    key = (rows << (bits + 1)) + ((1 << bits) - q)
    order = key.reshape(-1).sort(stable=True).indices.view(R, N)
    return order - rows * N
