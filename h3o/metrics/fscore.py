"""Reconstruction precision / recall / F-score of the Occ3D evaluation.

Per sample, the occupied voxels (not free, not 255, inside ``mask_camera``) of prediction and GT are
taken as point sets of voxel centres. Precision = fraction of predicted points whose nearest GT point is
strictly closer than ``threshold``; recall = fraction of GT points whose nearest predicted point is;
F = 2 / (1/P + 1/R). The three are averaged over samples.

Edge cases (documented choices):
- empty prediction: P = R = F = 0 (as the Occ3D code), whatever the GT;
- non-empty prediction but empty GT: no predicted point has a GT neighbour, so P = 0; R (0/0) is
  defined as 0; F = 0. So a sample where either side is empty scores 0, and it still counts in the mean.
- F = 0 when P or R is 0 (no epsilon in the harmonic mean).

Exactness: distances are computed between voxel *indices* (integers, so squared distances are exact)
and compared with ``threshold / voxel_size``. Centres in metres differ by 0.4 only up to rounding
(e.g. 0.39999999999999858), which would flip the strict test for face neighbours at the default
threshold, so at the default threshold only identical voxels match. (The Occ3D reference code builds
the centres as ``i * 0.4 + 0.2 - 40`` in floating point, where about half (float32) to two thirds
(float64) of the face-neighbour gaps come out just below 0.4 and so count: its F-scores can be higher
than this exact definition.) Nearest neighbours come from ``scipy.spatial.cKDTree`` (exact;
torch.cdist's mm mode is not).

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


def occupied_indices(labels: np.ndarray, free_id: int, mask: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) int64 indices of the voxels of an (X, Y, Z) grid that are neither free nor 255 (and in mask)."""
    occ = (labels != free_id) & (labels != IGNORE_INDEX)
    if mask is not None:
        occ &= mask.astype(bool)
    return np.argwhere(occ)


def precision_recall_fscore(pred_idx: np.ndarray, gt_idx: np.ndarray, radius: float) -> tuple[float, float, float]:
    """P, R, F of two (N, 3) point sets with the strict ``distance < radius`` rule and the edge cases above."""
    if len(pred_idx) == 0 or len(gt_idx) == 0:
        return 0.0, 0.0, 0.0
    d_pred, _ = cKDTree(gt_idx).query(pred_idx, k=1)
    d_gt, _ = cKDTree(pred_idx).query(gt_idx, k=1)
    p = float(np.mean(d_pred < radius))
    r = float(np.mean(d_gt < radius))
    f = 0.0 if p == 0.0 or r == 0.0 else 2.0 / (1.0 / p + 1.0 / r)
    return p, r, f


class ReconstructionFScore(Metric):
    """Occ3D reconstruction precision / recall / F-score, averaged over samples.

    Args:
        voxel_size: edge of a voxel in metres.
        range_min: lower grid corner (x, y, z) in metres; distances do not depend on it (kept so that
            ``occupied_points`` can return metres).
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
        idx = occupied_indices(labels, self.free_id, mask)
        return np.asarray(self.range_min) + (idx + 0.5) * self.voxel_size

    def update(self, pred: Tensor, target: Tensor, mask: Tensor | None = None) -> None:
        """pred, target: (B, X, Y, Z) integer labels; mask: (B, X, Y, Z) bool (``mask_camera``) or None."""
        check_label_grids(pred, target, mask, "ReconstructionFScore")
        if pred.dim() == 3:
            pred, target = pred[None], target[None]
            mask = None if mask is None else mask[None]
        pred_np, target_np = pred.cpu().numpy(), target.cpu().numpy()
        mask_np = None if mask is None else mask.cpu().numpy()
        radius = self.threshold / self.voxel_size
        sums = torch.zeros(3, dtype=torch.long)
        for b in range(pred_np.shape[0]):
            m = None if mask_np is None else mask_np[b]
            prf = precision_recall_fscore(
                occupied_indices(pred_np[b], self.free_id, m),
                occupied_indices(target_np[b], self.free_id, m),
                radius,
            )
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
