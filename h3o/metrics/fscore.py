"""Reconstruction precision / recall / F-score, as the official Occ3D script computes them.

Definition (``Metric_FScore`` of the CVPR 2023 occupancy challenge code, called there with
``threshold_acc = threshold_complete = 0.4``, ``void = [17, 255]``, ``use_image_mask=True``): per sample,
voxels outside ``mask_camera`` are set to 255 in both grids, and the voxels that are neither free nor 255
become points at their centres, built in float64 per axis as ``index * voxel + voxel / 2 + range_min``.
Precision = fraction of predicted points whose nearest GT point is strictly closer than the threshold;
recall = fraction of GT points whose nearest predicted point is; F = 2 / (1/(P + eps) + 1/(R + eps))
with eps = 1e-8. P, R and F are averaged over samples (per sample, then the mean).

The float centres matter: two face neighbours lie 0.4 m apart only up to rounding, and for about two
thirds of the pairs the computed distance comes out just below 0.4 (e.g. 0.39999999999999858), so they
count as matches at the strict 0.4 m threshold. Published F-scores include that effect, so we build the
centres with the same operations in the same order; an "exact" integer-distance variant (only identical
voxels match at 0.4 m) scores lower and matches no published number, so it is not offered.

Edge cases: an empty prediction scores P = R = F = 0 (as the script). The script fails on an empty GT
with a non-empty prediction (its k-d tree is empty); here P = 0 (no GT neighbour), R = 0 (0/0 taken as
0) and F = 1e-8 from the eps formula. Every sample counts in the mean. Nearest neighbours come from
``scipy.spatial.cKDTree`` (exact Euclidean distances, like the script's sklearn KDTree).

DDP: the per-sample P, R, F are accumulated as int64 fixed-point numbers (units of 2**-40), so the
summed state and hence ``compute()`` are bit-identical whatever the number of processes or the order
of the samples. The rounding is below 1e-12 per sample.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor
from torchmetrics import Metric

from h3o.data.classes import IGNORE_INDEX
from h3o.metrics.occ3d import check_label_grids

_FIXED = float(2**40)
EPS = 1e-8
"""The epsilon of the official harmonic mean."""


def occupied_points(
    labels: np.ndarray, free_id: int, voxel_size: float, range_min, mask: np.ndarray | None = None
) -> np.ndarray:
    """(N, 3) float64 centres in metres of the voxels of an (X, Y, Z) grid that are neither free nor 255
    (and inside ``mask``), computed as the official script does: ``index * voxel + voxel / 2 + range_min``."""
    occ = (labels != free_id) & (labels != IGNORE_INDEX)
    if mask is not None:
        occ &= mask.astype(bool)
    idx = np.nonzero(occ)
    return np.stack(
        [idx[a].astype(np.int64) * float(voxel_size) + float(voxel_size) / 2 + float(range_min[a]) for a in range(3)],
        axis=1,
    ).reshape(-1, 3)


def precision_recall_fscore(pred_pts: np.ndarray, gt_pts: np.ndarray, threshold: float) -> tuple[float, float, float]:
    """P, R, F of two (N, 3) point sets with the strict ``distance < threshold`` rule and the edge cases above."""
    if len(pred_pts) == 0:
        return 0.0, 0.0, 0.0
    if len(gt_pts) == 0:
        p = r = 0.0
    else:
        d_pred, _ = cKDTree(gt_pts).query(pred_pts, k=1)
        d_gt, _ = cKDTree(pred_pts).query(gt_pts, k=1)
        p = float(np.mean(d_pred < threshold))
        r = float(np.mean(d_gt < threshold))
    f = 2.0 / (1.0 / (p + EPS) + 1.0 / (r + EPS))
    return p, r, f


class ReconstructionFScore(Metric):
    """Occ3D reconstruction precision / recall / F-score (the official definition), averaged over samples.

    Args:
        voxel_size: edge of a voxel in metres.
        range_min: lower grid corner (x, y, z) in metres; it enters the rounding of the centres, as in
            the official script.
        threshold: distance threshold in metres (strict); default the voxel size.
        free_id: label of free space.

    ``compute()`` returns a dict of float64 tensors in [0, 1]: ``precision``, ``recall``, ``fscore``
    (NaN before any sample) and ``num_samples`` (int64).
    """

    full_state_update = False
    higher_is_better = True
    is_differentiable = False

    def __init__(
        self,
        voxel_size: float = 0.4,
        range_min=(-40.0, -40.0, -1.0),
        threshold: float | None = None,
        free_id: int = 17,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        self.voxel_size = float(voxel_size)
        self.range_min = tuple(float(v) for v in range_min)
        self.threshold = self.voxel_size if threshold is None else float(threshold)
        self.free_id = free_id
        for name in ("sum_precision", "sum_recall", "sum_fscore", "num_samples"):
            self.add_state(name, torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def occupied_points(self, labels: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) float64 centres in metres of the occupied voxels of one (X, Y, Z) grid."""
        return occupied_points(labels, self.free_id, self.voxel_size, self.range_min, mask)

    def update(self, pred: Tensor, target: Tensor, mask: Tensor | None = None) -> None:
        """pred, target: (B, X, Y, Z) integer labels; mask: (B, X, Y, Z) bool (``mask_camera``) or None."""
        check_label_grids(pred, target, mask, "ReconstructionFScore")
        if pred.dim() == 3:
            pred, target = pred[None], target[None]
            mask = None if mask is None else mask[None]
        pred_np, target_np = pred.cpu().numpy(), target.cpu().numpy()
        mask_np = None if mask is None else mask.cpu().numpy()
        sums = torch.zeros(3, dtype=torch.long)
        for b in range(pred_np.shape[0]):
            m = None if mask_np is None else mask_np[b]
            pts_pred, pts_gt = self.occupied_points(pred_np[b], m), self.occupied_points(target_np[b], m)
            prf = precision_recall_fscore(pts_pred, pts_gt, self.threshold)
            sums += torch.tensor([round(v * _FIXED) for v in prf], dtype=torch.long)
        dev = self.num_samples.device
        self.sum_precision += sums[0].to(dev)
        self.sum_recall += sums[1].to(dev)
        self.sum_fscore += sums[2].to(dev)
        self.num_samples += pred_np.shape[0]

    def compute(self) -> dict[str, Tensor]:
        n = self.num_samples.double()

        def mean(s: Tensor) -> Tensor:
            return s.double() / _FIXED / n if n > 0 else torch.tensor(float("nan"), dtype=torch.float64)

        return {
            "precision": mean(self.sum_precision),
            "recall": mean(self.sum_recall),
            "fscore": mean(self.sum_fscore),
            "num_samples": self.num_samples.clone(),
        }
