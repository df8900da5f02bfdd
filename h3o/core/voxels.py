"""Points to voxels: which voxel a point lies in, and the class a voxel takes from the labelled points it holds
(the majority vote by which Occ3D's voxels take their class)."""

from __future__ import annotations

import torch
from torch import Tensor


def voxel_index(points: Tensor, range_min, voxel_size: float, shape) -> tuple[Tensor, Tensor]:
    """The voxel each of ``points`` (P, 3) lies in: (P_in,) int64 flat (row-major X, Y, Z) indices of the
    points inside the grid of ``shape``, and (P,) bool which points those are."""
    idx = torch.floor((points - points.new_tensor(range_min)) / voxel_size).long()
    inside = ((idx >= 0) & (idx < torch.tensor(shape, device=points.device))).all(-1)
    idx = idx[inside]
    return (idx[:, 0] * shape[1] + idx[:, 1]) * shape[2] + idx[:, 2], inside


def majority_classes(points: Tensor, classes: Tensor, num_classes: int, range_min, voxel_size: float, shape) -> Tensor:
    """(X * Y * Z,) int64: the most frequent of ``classes`` (P,) int64 in [0, num_classes) among the ``points``
    (P, 3) each voxel holds (the lowest id on a tie; the Occ3D labels' majority vote), -1 for a voxel
    holding none; points outside the grid are dropped."""
    flat, inside = voxel_index(points, range_min, voxel_size, shape)
    V = shape[0] * shape[1] * shape[2]
    K = num_classes
    # counts of the (voxel, class) pairs present only: memory follows the points, not V * K
    pairs, counts = torch.unique(flat * K + classes[inside], return_counts=True)
    voxel, cls = pairs // K, pairs % K
    score = counts * K + (K - 1 - cls)  # the larger count first, then the lower id
    best = torch.full((V,), -1, dtype=torch.int64, device=points.device)
    best.scatter_reduce_(0, voxel, score, reduce="amax", include_self=True)
    return torch.where(best >= 0, K - 1 - best % K, best)
