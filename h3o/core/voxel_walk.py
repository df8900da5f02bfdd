"""The exact voxel walk (Amanatides-Woo): the first voxel of a boolean grid that each ray enters.

One traversal serves the metrics (RayIoU's LiDAR-like rays, ``h3o.metrics.rayiou``) and the renderer's
label geometry (where a camera ray first enters a voxel holding a LiDAR point, ``h3o.model.rays``).
It works in voxel units: voxel ``[i, j, k]`` spans ``[i, i+1) x [j, j+1) x [k, k+1)``.
"""

from __future__ import annotations

import torch
from torch import Tensor


def first_hit(occupied: Tensor, origins: Tensor, directions: Tensor):
    """The first voxel of ``occupied`` along each ray, by exact voxel traversal, vectorised over rays.

    The loop runs at most X + Y + Z times and keeps only the rays still walking, so memory is O(N)
    whatever the ray lengths.

    Args:
        occupied: (X, Y, Z) bool grid.
        origins: (N, 3) ray origins in voxel units, inside the grid.
        directions: (N, 3) unit directions (voxel units).
    Returns:
        t_entry: (N,) float64 distance (voxel units) from the origin to where the ray enters the hit
        voxel (0 when the origin's own voxel is occupied); t_exit: (N,) where it leaves it, or leaves
        the last voxel inside the grid when there is no hit; index: (N, 3) int64 that voxel; hit: (N,) bool.
    """
    if occupied.dim() != 3 or origins.shape != directions.shape or origins.dim() != 2 or origins.shape[-1] != 3:
        raise ValueError(
            f"first_hit: expected occupied (X, Y, Z) and origins/directions (N, 3), got "
            f"{tuple(occupied.shape)}, {tuple(origins.shape)}, {tuple(directions.shape)}"
        )
    dev = occupied.device
    size = torch.tensor(occupied.shape, device=dev)
    o = origins.to(dev, torch.float64)
    d = directions.to(dev, torch.float64)
    n = o.shape[0]
    v = o.floor().long()
    if ((v < 0) | (v >= size)).any():
        raise ValueError("first_hit: every ray origin must lie inside the grid")
    step = torch.where(d >= 0, 1, -1)
    inf = torch.tensor(float("inf"), dtype=torch.float64, device=dev)
    tmax = torch.where(d != 0, (v + (step > 0).long() - o) / d, inf)
    tdelta = torch.where(d != 0, step / d, inf)
    strides = torch.tensor([occupied.shape[1] * occupied.shape[2], occupied.shape[2], 1], device=dev)
    occ_flat = occupied.reshape(-1).bool()

    t_entry = torch.zeros(n, dtype=torch.float64, device=dev)
    t_exit = torch.zeros(n, dtype=torch.float64, device=dev)
    index = torch.zeros(n, 3, dtype=torch.long, device=dev)
    hit = torch.zeros(n, dtype=torch.bool, device=dev)
    ray = torch.arange(n, device=dev)
    entered = torch.zeros(n, dtype=torch.float64, device=dev)  # where each walking ray entered its current voxel
    while ray.numel():
        tx, ty, tz = tmax.unbind(1)
        axis = torch.where(tx < ty, torch.where(tx < tz, 0, 2), torch.where(ty < tz, 1, 2))[:, None]
        leave = tmax.gather(1, axis)[:, 0]
        is_occ = occ_flat[(v * strides).sum(1)]
        v_next = v.scatter_add(1, axis, step.gather(1, axis))
        inside = ((v_next >= 0) & (v_next < size)).all(1)
        done = is_occ | ~inside
        tmax = tmax.scatter_add(1, axis, tdelta.gather(1, axis))
        if bool(done.any()):
            # one nonzero each for the finished and the walking rays, then index_select: cheaper
            # than boolean-mask indexing of every state tensor (a nonzero each)
            sel = done.nonzero()[:, 0]
            r = ray[sel]
            t_entry[r] = entered[sel]
            t_exit[r] = leave[sel]
            index[r] = v[sel]
            hit[r] = is_occ[sel]
            sel = (~done).nonzero()[:, 0]
            ray, v_next, step, leave, tmax, tdelta = (x.index_select(0, sel) for x in (ray, v_next, step, leave, tmax, tdelta))
        v, entered = v_next, leave
    return t_entry, t_exit, index, hit
