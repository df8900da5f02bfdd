"""The rays the renderer casts: which labelled pixels a training step draws (``model.renderer.ray_draw``),
the rays of a camera's pixels in the order they are rendered, and the beyond-grid rule
(``model.renderer.beyond_grid``) with the LiDAR-point voxels that ``model.aux.depth.target: voxel_entry`` needs."""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import Tensor

from h3o.core.geometry import grid_shape, pixel_rays
from h3o.model.raymarch import first_entry, majority_classes, point_voxel_grid, ray_box_intersect

DRAW_MODES = ("per_head", "most_labelled", "uniform", "balanced")

BALANCE_STRENGTH = 0.005
"""lambda of the class-balanced draw's weight exp(lambda (max_c N_c / N_c - 1)) (RenderOcc's value)."""


def class_balanced_log_weights(classes: Tensor, candidates: Tensor, strength: float = BALANCE_STRENGTH) -> Tensor:
    """(P,) float64 log draw weights of the ``candidates`` (P,) bool pixels from their classes (P,) int64 (255 =
    none): ``strength x (max_c N_c / N_c - 1)`` with N_c the candidates of class c, so the most frequent class
    has 0 and a class k times rarer ``strength (k - 1)``; a pixel without a class has 0, one outside the
    candidates -inf. Kept as logarithms: a class a million times rarer than the road weighs e^5000, beyond float64."""
    labelled = candidates & (classes != 255)
    logw = torch.where(candidates, 0.0, float("-inf")).to(torch.float64)
    if labelled.any():
        counts = torch.bincount(classes[labelled], minlength=int(classes[labelled].max()) + 1).to(torch.float64)
        ratio = counts.max() / counts.clamp_min(1.0)
        logw[labelled] = strength * (ratio[classes[labelled]] - 1.0)
    return logw


def class_balanced_weights(classes: Tensor, candidates: Tensor, strength: float = BALANCE_STRENGTH) -> Tensor:
    """(P,) float64 draw weights ``exp(class_balanced_log_weights)``: ``exp(strength x (max_c N_c / N_c - 1))``,
    1 for the most frequent class and for a pixel without a class, 0 outside the ``candidates``."""
    return class_balanced_log_weights(classes, candidates, strength).exp()


def weighted_draw(log_weights: Tensor, k: int, generator: torch.Generator | None = None) -> Tensor:
    """(min(k, P),) int64 indices drawn without replacement from P items, each next one with probability
    proportional to its weight among those left, from their (P,) ``log_weights`` (-inf = never drawn).

    The Gumbel top-k draw: the k largest of log w_i + G_i with G_i = -log(-log u_i) independent Gumbel
    noise has exactly that law (the k largest of Efraimidis and Spirakis' keys u_i^(1/w_i)). Unlike
    ``torch.multinomial`` it has no limit of 2^24 items and takes weights as logarithms, so none overflows.
    """
    u = torch.rand(log_weights.shape, dtype=torch.float64, device=log_weights.device, generator=generator)
    keys = log_weights.to(torch.float64) - torch.log(-torch.log(u))
    return keys.topk(min(k, keys.numel())).indices


def draw_rays(usable: Tensor, k: int, mode: str = "per_head", generator: torch.Generator | None = None,
              classes: Tensor | None = None) -> Tensor:
    """Indices of at most ``k`` pixels drawn at random among those some head may use.

    Args:
        usable: (H, P) bool: pixel p is supervised by head h (labelled, and kept by the beyond-grid rule).
        k: rays to draw (0 = every usable pixel).
        mode: 'per_head' (each head's usable pixels get an equal share, ``k // H`` rays at least where
            it has that many: a head whose pixels are also another's is not crowded out, and one whose
            pixels are few keeps all of them, the rest of its share going to the others),
            'most_labelled' (pixels used by the most heads first, random within a count),
            'uniform' (at random among pixels used by any head) or 'balanced' (without replacement with
            probability proportional to ``class_balanced_weights``: rare classes more often, RenderOcc's draw).
        classes: (P,) int64 class of each pixel (255 = none), for 'balanced'.
    Returns:
        (min(k, usable pixels),) int64 pixel indices (every usable pixel, in index order, when k = 0
        or there are at most k of them).
    """
    if usable.dim() == 1:
        usable = usable[None]
    any_usable = usable.any(0)
    idx = any_usable.nonzero().squeeze(1)
    if not k or idx.numel() <= k:
        return idx
    key = torch.rand(usable.shape[1], device=usable.device, generator=generator)
    if mode == "uniform":
        return idx[key[idx].argsort()[:k]]
    if mode == "balanced":
        if classes is None:
            raise ValueError("model.renderer.ray_draw=balanced needs a semantic label map (semantics or semantics_dense)")
        logw = class_balanced_log_weights(classes.reshape(-1), any_usable)
        return idx[weighted_draw(logw[idx], k, generator)].sort().values
    if mode == "most_labelled":
        count = usable.sum(0)
        order = (key[idx] - count[idx].to(key.dtype)).argsort()  # a larger count always sorts first; ties at random
        return idx[order[:k]]
    if mode != "per_head":
        raise ValueError(f"model.renderer.ray_draw must be one of {DRAW_MODES}, got {mode!r}")
    # per head: its pixels in key order; heads take turns, each its next not yet drawn pixel, so that
    # every head ends with a share of k / H (or all of its pixels, when it has fewer)
    H = usable.shape[0]
    taken = torch.zeros(usable.shape[1], dtype=torch.bool, device=usable.device)
    chosen = []
    remaining = k
    active = list(range(H))
    while remaining > 0 and active:
        share = max(1, remaining // len(active))
        still = []
        for h in active:
            cand = (usable[h] & ~taken).nonzero().squeeze(1)
            if cand.numel() == 0:
                continue
            pick = cand[key[cand].argsort()[: min(share, remaining)]]
            taken[pick] = True
            chosen.append(pick)
            remaining -= pick.numel()
            if cand.numel() > pick.numel():
                still.append(h)
            if remaining <= 0:
                break
        active = still
    return torch.cat(chosen).sort().values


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
    """(R,) bool for rays (R, 3) with LiDAR depths (R,): no LiDAR point (depth <= 0), or its point before
    the ray leaves the grid's box."""
    _, t_far = ray_box_intersect(origins, dirs, range_min, range_max, near)
    return (depth <= 0) | (depth <= t_far)


def kept_pixel_mask(batch: dict, range_min, range_max, near: float, surface: Tensor | None = None) -> Tensor:
    """(B, N, h, w) bool: the pixels whose labels the volume can explain, cast with ``cam2ego`` (B, N, 4, 4)
    and ``label_intrinsics`` (B, N, 3, 3) (``model.renderer.beyond_grid: ignore``):

    - a pixel with a LiDAR point (``depth`` (B, N, h, w) > 0): the point lies before the ray leaves the grid;
    - a pixel without one (a dense label: segmenter semantics, foundation-model normals): its ray enters
      a voxel of ``surface`` (B, X, Y, Z) (the sample's LiDAR surface, ``lidar_surface``) inside the
      grid: a ray that crosses no voxel the LiDAR saw occupied most likely ends beyond the grid, and its
      label would paint a far-away class onto the grid's edge. Without ``surface`` such pixels are kept;
    - a sky pixel (``depth`` < 0: the ray meets no surface) has no surface label to keep.
    """
    depth = batch["depth"]
    B, N, h, w = depth.shape
    out = []
    for b in range(B):
        origins, dirs = pixel_rays(batch["cam2ego"][b], batch["label_intrinsics"][b], (h, w))
        origins, dirs = origins.reshape(-1, 3), dirs.reshape(-1, 3)
        d = depth[b].reshape(-1).to(dirs.dtype)
        keep = inside_grid(origins, dirs, d, range_min, range_max, near) & (d >= 0)
        if surface is not None:
            dense = (d == 0).nonzero().squeeze(1)
            if dense.numel():
                _, hit = first_entry(origins[dense], dirs[dense], surface[b], range_min, range_max, voxel_size_of(range_min, range_max, surface.shape[1:]))
                keep[dense] = hit
        out.append(keep.view(N, h, w))
    return torch.stack(out)


def voxel_size_of(range_min, range_max, shape) -> float:
    """The voxel edge of a grid of ``shape`` over the box (cubic voxels)."""
    return (float(range_max[0]) - float(range_min[0])) / int(shape[0])


def label_points(cam2ego: Tensor, intrinsics: Tensor, depth: Tensor, keep: Tensor | None = None) -> Tensor:
    """(P, 3) ego-frame points of the label pixels ``keep`` ((N * h * w,) bool; None: every pixel with a depth)
    of N cameras, in ``keep``'s order, each back-projected from its pixel centre to its ``depth`` (N, h, w)
    camera-z metres (``pixel_rays`` of ``cam2ego`` (N, 4, 4) and the label ``intrinsics`` (N, 3, 3), in their
    dtype). ``keep`` selects pixels with a depth (> 0) only, so that per-pixel values indexed by it (a class)
    pair with the points."""
    origins, dirs = pixel_rays(cam2ego, intrinsics, tuple(depth.shape[-2:]))
    d = depth.reshape(-1).to(dirs.dtype)
    on = d > 0 if keep is None else keep
    return origins.reshape(-1, 3)[on] + d[on, None] * dirs.reshape(-1, 3)[on]


def lidar_voxels(batch: dict, range_min, range_max, voxel_size: float) -> Tensor:
    """(B, X, Y, Z) bool: the voxels holding a point of a sample's LiDAR depth labels (every labelled
    pixel of every camera of ``depth`` (B, N, h, w), back-projected)."""
    shape = grid_shape(range_min, range_max, voxel_size)
    return torch.stack([point_voxel_grid(label_points(batch["cam2ego"][b], batch["label_intrinsics"][b], batch["depth"][b]),
                                         range_min, voxel_size, shape) for b in range(batch["depth"].shape[0])])


def close_layers(occupied: Tensor, radius: int) -> Tensor:
    """(B, X, Y, Z) bool closed in each z layer (dilation then erosion by a (2r+1)^2 square in the
    x-y plane): gaps of up to 2r voxels between occupied voxels of a layer fill, the outline does not
    grow. The LiDAR label points of a far road are a few voxels apart; closing makes them a surface."""
    if radius <= 0:
        return occupied
    B, X, Y, Z = occupied.shape
    x = occupied.permute(0, 3, 1, 2).reshape(B * Z, 1, X, Y).float()
    k, p = 2 * radius + 1, radius
    dil = torch.nn.functional.max_pool2d(x, k, 1, p)
    closed = -torch.nn.functional.max_pool2d(-dil, k, 1, p)
    return (closed > 0.5).view(B, Z, X, Y).permute(0, 2, 3, 1) | occupied


def lidar_classes(batch: dict, labels: Tensor, num_classes: int, free_id: int | None, range_min, range_max,
                  voxel_size: float) -> Tensor:
    """(B, X * Y * Z) int64: each voxel's majority class (``majority_classes``) among the LiDAR points of a
    sample (every pixel of ``depth`` (B, N, h, w) with a depth, back-projected as ``lidar_voxels`` does)
    that carry a class of ``labels`` (B, N, h, w) other than free (``free_id``); -1 for a voxel holding none."""
    shape = grid_shape(range_min, range_max, voxel_size)
    out = []
    for b in range(batch["depth"].shape[0]):
        c = labels[b].reshape(-1).long()
        on = (c >= 0) & (c < num_classes) & (c != (-1 if free_id is None else free_id)) & (batch["depth"][b].reshape(-1) > 0)
        pts = label_points(batch["cam2ego"][b], batch["label_intrinsics"][b], batch["depth"][b], on)
        out.append(majority_classes(pts, c[on], num_classes, range_min, voxel_size, shape))
    return torch.stack(out)


def lidar_surface(batch: dict, range_min, range_max, voxel_size: float, closing: int) -> Tensor:
    """(B, X, Y, Z) bool: ``lidar_voxels`` closed per layer by ``closing`` voxels (``close_layers``):
    the surface the voxel-entry depth and the beyond-grid rule of dense labels walk to."""
    return close_layers(lidar_voxels(batch, range_min, range_max, voxel_size), closing)


def label_geometry_key(batch: dict, b: int) -> tuple | None:
    """What sample ``b``'s label geometry (``lidar_surface``, ``kept_pixel_mask``; ``lidar_classes`` also on the
    sample's semantic labels, which no transform changes without changing its cameras) depends on, as a hashable
    key: its token, camera poses and label intrinsics (which an augmentation's crop or flip changes) and a
    fingerprint of its LiDAR depth map; None when the batch has no tokens."""
    tokens = batch.get("token")
    if tokens is None:
        return None
    d = batch["depth"][b]
    fingerprint = (tuple(d.shape), float(d.double().sum()), int((d != 0).sum()), float((d * d).double().sum()))
    return (str(tokens[b]), batch["cam2ego"][b].cpu().numpy().tobytes(), batch["label_intrinsics"][b].cpu().numpy().tobytes(), fingerprint)


class GeometryCache:
    """A bounded least-recently-used store of each sample's label geometry (``label_geometry_key`` -> value).

    The LiDAR surface and the beyond-grid mask of a sample depend on its labels and cameras only, not on the
    model: the voxel walk behind them runs once per sample instead of once per step (about 40 ms a sample at
    the demo scale on 2 CPU cores). ``size`` entries at most (0 = no caching)."""

    def __init__(self, size: int):
        self.size = int(size)
        self.store: OrderedDict = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, key, compute):
        """The value stored under ``key``, else ``compute()`` (stored when ``key`` is not None)."""
        if key is None or self.size <= 0:
            return compute()
        if key in self.store:
            self.store.move_to_end(key)
            self.hits += 1
            return self.store[key]
        self.misses += 1
        value = compute()
        self.store[key] = value
        if len(self.store) > self.size:
            self.store.popitem(last=False)
        return value
