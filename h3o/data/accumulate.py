"""3D labels built the way Occ3D builds its ground truth: the LiDAR points of several poses accumulated in one
ego frame and voxelized (``data.train_occ: accumulated``).

A voxel holding labelled points takes their most frequent class; a voxel that a LiDAR ray crosses before its
return is observed free; every other voxel is unobserved (255, no label): occluded space behind the surfaces, and
whatever no pose's LiDAR saw. Points of a movable class seen from another pose land where the object *was*
(they smear along its path) unless the neighbour views drop them (``data.neighbour_drop_dynamic``, on by
default, as Occ3D accumulates only the static scene across frames). Validation keeps the exact labels.

The rays are those of the label pixels with a LiDAR depth (> 0) of every pose; a sky pixel (depth < 0) or a pixel
without a return says nothing about the voxels along it (a LiDAR without a return has no range).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from h3o.core.geometry import grid_shape, pixel_rays
from h3o.core.voxels import majority_classes, voxel_index
from h3o.data.classes import IGNORE_INDEX


def traversed_voxels(origins: Tensor, dirs: Tensor, t_end: Tensor, range_min, voxel_size: float, shape, step_ratio: float = 0.25,
                     chunk: int = 8192) -> Tensor:
    """(X * Y * Z,) bool: the voxels that the rays ``o + t d`` (R, 3) cross for ``0 <= t < t_end`` (R,), sampled every
    ``step_ratio`` x ``voxel_size`` metres along each ray (a voxel crossed over less than that may be missed)."""
    V = shape[0] * shape[1] * shape[2]
    out = torch.zeros(V, dtype=torch.bool)
    if origins.shape[0] == 0:
        return out
    step_t = step_ratio * voxel_size / dirs.norm(dim=-1)  # (R,) metric step in units of t
    n = torch.ceil(t_end / step_t).clamp(min=0).long()
    for s in range(0, origins.shape[0], chunk):
        sl = slice(s, s + chunk)
        m = int(n[sl].max()) if n[sl].numel() else 0
        if m == 0:
            continue
        t = (torch.arange(m, dtype=dirs.dtype) + 0.5)[None] * step_t[sl, None]  # (r, m)
        keep = t < t_end[sl, None]
        pts = origins[sl, None] + t[..., None] * dirs[sl, None]
        flat, _ = voxel_index(pts[keep], range_min, voxel_size, shape)
        out[flat] = True
    return out


def accumulated_labels(cam2ego: Tensor, intrinsics: Tensor, depth: Tensor, semantics: Tensor, range_min, range_max,
                       voxel_size: float, num_classes: int, free_id: int) -> Tensor:
    """(X, Y, Z) uint8 labels of the views' LiDAR 2D labels accumulated: the majority class of the points a voxel
    holds, ``free_id`` where a ray crosses it before its return (and no point lies in it), 255 elsewhere.

    Args:
        cam2ego: (V, 4, 4) every view's camera in the current ego frame (a neighbouring pose's cameras too);
        intrinsics: (V, 3, 3) of the label maps; depth: (V, h, w) camera-z metres (> 0 a return; 0 none; < 0 sky);
        semantics: (V, h, w) class ids (255 or free: the point's voxel is occupied but of no known class, 255).
    """
    shape = grid_shape(range_min, range_max, voxel_size)
    origins, dirs = pixel_rays(cam2ego.double(), intrinsics.double(), tuple(depth.shape[-2:]))
    origins, dirs = origins.reshape(-1, 3), dirs.reshape(-1, 3)
    d = depth.reshape(-1).double()
    cls = semantics.reshape(-1).long()
    ret = d > 0
    free = traversed_voxels(origins[ret], dirs[ret], d[ret], range_min, voxel_size, shape)
    pts = origins[ret] + d[ret, None] * dirs[ret]
    c = cls[ret]
    known = (c >= 0) & (c < num_classes) & (c != free_id)
    voted = majority_classes(pts[known], c[known], num_classes, range_min, voxel_size, shape)
    hit, _ = voxel_index(pts, range_min, voxel_size, shape)
    labels = torch.full((shape[0] * shape[1] * shape[2],), IGNORE_INDEX, dtype=torch.int64)
    labels[free] = free_id
    labels[hit] = IGNORE_INDEX  # a return's voxel is occupied: free only if no point lies in it
    labels = torch.where(voted >= 0, voted, labels)
    return labels.to(torch.uint8).view(*shape)


def accumulated_sample_labels(raw: dict, range_min, range_max, voxel_size: float, num_classes: int, free_id: int,
                              dynamic_ids=()) -> np.ndarray:
    """``accumulated_labels`` of a raw sample (``load_raw_sample`` with the depth and semantic maps, and its
    ``neighbours`` where read): its own cameras' labels and every neighbouring pose's, whose pixels of a class in
    ``dynamic_ids`` are dropped (the object may have moved). (X, Y, Z) uint8 numpy."""
    cams = [torch.as_tensor(raw["cam2ego"]).double()]
    Ks = [torch.as_tensor(raw["label_intrinsics"]).double()]
    depth = [torch.as_tensor(raw["depth"]).double()]
    sem = [torch.as_tensor(raw["semantics"]).long()]
    nb = raw.get("neighbours")
    if nb is not None:
        nb_sem = torch.as_tensor(nb["semantics"]).long().flatten(0, 1)
        nb_depth = torch.as_tensor(nb["depth"]).double().flatten(0, 1)
        if len(dynamic_ids):
            nb_depth = torch.where(torch.isin(nb_sem, torch.as_tensor(list(dynamic_ids))), torch.zeros_like(nb_depth), nb_depth)
        cams.append(torch.as_tensor(nb["cam2ego"]).double().flatten(0, 1))
        Ks.append(torch.as_tensor(nb["label_intrinsics"]).double().flatten(0, 1))
        depth.append(nb_depth)
        sem.append(nb_sem)
    out = accumulated_labels(torch.cat(cams), torch.cat(Ks), torch.cat(depth), torch.cat(sem), range_min, range_max, voxel_size,
                             num_classes, free_id)
    return out.numpy()
