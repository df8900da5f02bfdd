"""The rays the renderer casts: which labelled pixels a training step draws (``model.renderer.ray_draw``),
the rays of a camera's pixels in the order they are rendered, and the beyond-grid rule
(``model.renderer.beyond_grid``) with the LiDAR-point voxels that ``model.aux.depth.target: voxel_entry`` needs."""

from __future__ import annotations

import torch
from torch import Tensor

from h3o.core.geometry import grid_shape, pixel_rays
from h3o.model.raymarch import point_voxel_grid, ray_box_intersect


def draw_rays(count: Tensor, k: int, priority: bool, generator: torch.Generator | None = None) -> Tensor:
    """Indices of at most ``k`` pixels drawn at random among those with ``count > 0``.

    Args:
        count: (P,) number of heads that label each pixel.
        k: rays to draw (0 = every labelled pixel).
        priority: draw pixels with the largest count first (random within a count), else uniformly.
    Returns:
        (min(k, labelled),) int64 pixel indices (all labelled pixels, in index order, when k = 0 or
        there are at most k of them).
    """
    idx = (count > 0).nonzero().squeeze(1)
    if not k or idx.numel() <= k:
        return idx
    key = torch.rand(idx.numel(), device=idx.device, generator=generator)
    if priority:
        key = key - count[idx].to(key.dtype)  # a larger count always sorts first; ties at random
    return idx[key.argsort()[:k]]


def span_order(origins: Tensor, dirs: Tensor, range_min, range_max, near: float) -> Tensor:
    """(R,) the permutation that sorts rays (R, 3) by their length inside the grid's box."""
    with torch.no_grad():
        t_near, t_far = ray_box_intersect(origins, dirs, range_min, range_max, near)
        return ((t_far - t_near) * dirs.norm(dim=-1)).argsort()


def camera_rays(cam2ego: Tensor, intrinsics: Tensor, size: tuple[int, int], idx: Tensor | None, jitter: bool,
                range_min, range_max, near: float):
    """The rays of one batch element's pixels, ordered by their length inside the grid so that
    each chunk pads to a similar sample count.

    Args:
        cam2ego: (N, 4, 4); intrinsics: (N, 3, 3) at ``size`` (h, w); idx: flat (camera, pixel)
            indices into N*h*w of the pixels to cast (None = all); jitter: random offsets along
            the rays (else step centres).
    Returns:
        idx (R,) in the rays' order, origins (R, 3), dirs (R, 3), cam_rot (R, 3, 3), jitter (R,).
    """
    h, w = size
    origins, dirs = pixel_rays(cam2ego, intrinsics, (h, w))
    origins, dirs = origins.reshape(-1, 3), dirs.reshape(-1, 3)
    if idx is None:
        idx = torch.arange(origins.shape[0], device=origins.device)
    else:
        origins, dirs = origins[idx], dirs[idx]
    order = span_order(origins, dirs, range_min, range_max, near)
    idx, origins, dirs = idx[order], origins[order], dirs[order]
    cam_rot = cam2ego[idx // (h * w), :3, :3]
    offsets = torch.rand_like(idx, dtype=dirs.dtype) if jitter else torch.full_like(idx, 0.5, dtype=dirs.dtype)
    return idx, origins, dirs, cam_rot, offsets


def inside_grid(origins: Tensor, dirs: Tensor, depth: Tensor, range_min, range_max, near: float) -> Tensor:
    """(R,) bool for rays (R, 3) with LiDAR depths (R,): no LiDAR label (depth 0), or its point before
    the ray leaves the grid's box: the pixels ``beyond_grid: ignore`` keeps."""
    _, t_far = ray_box_intersect(origins, dirs, range_min, range_max, near)
    return (depth <= 0) | (depth <= t_far)


def kept_pixel_mask(batch: dict, range_min, range_max, near: float) -> Tensor:
    """(B, N, h, w) bool: ``inside_grid`` at every pixel of the batch's LiDAR ``depth`` maps (B, N, h, w),
    cast with ``cam2ego`` (B, N, 4, 4) and ``label_intrinsics`` (B, N, 3, 3)."""
    depth = batch["depth"]
    B, N, h, w = depth.shape
    out = []
    for b in range(B):
        origins, dirs = pixel_rays(batch["cam2ego"][b], batch["label_intrinsics"][b], (h, w))
        out.append(inside_grid(origins.reshape(-1, 3), dirs.reshape(-1, 3), depth[b].reshape(-1).to(dirs.dtype),
                               range_min, range_max, near).view(N, h, w))
    return torch.stack(out)


def lidar_voxels(batch: dict, range_min, range_max, voxel_size: float) -> Tensor:
    """(B, X, Y, Z) bool: the voxels holding a point of a sample's LiDAR depth labels (every labelled
    pixel of every camera of ``depth`` (B, N, h, w), back-projected)."""
    depth = batch["depth"]
    B, N, h, w = depth.shape
    shape = grid_shape(range_min, range_max, voxel_size)
    out = []
    for b in range(B):
        origins, dirs = pixel_rays(batch["cam2ego"][b], batch["label_intrinsics"][b], (h, w))
        d = depth[b].reshape(-1).to(dirs.dtype)
        on = d > 0
        pts = origins.reshape(-1, 3)[on] + d[on, None] * dirs.reshape(-1, 3)[on]
        out.append(point_voxel_grid(pts, range_min, voxel_size, shape))
    return torch.stack(out)
