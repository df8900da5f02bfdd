"""Differentiable volume rendering along camera rays through a voxel grid (functional core).

Rays are ``p(t) = o + t * d`` with ``d`` scaled so that ``t`` is the camera-z depth of ``p``
(see ``h3o.core.geometry.pixel_rays``). Samples are taken at a fixed metric step ``ratio * voxel_size``
from where the ray enters the grid's box to where it leaves it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from h3o.core.voxel_walk import first_hit
from h3o.core.voxels import majority_classes, voxel_index  # noqa: F401  (the renderer's names for them)


def ray_box_intersect(origins: Tensor, dirs: Tensor, box_min, box_max, near: float = 0.0):
    """Slab test of rays against an axis-aligned box.

    Args:
        origins, dirs: (R, 3).
        box_min, box_max: 3 floats.
        near: smallest allowed t.
    Returns:
        t_near, t_far: (R,); a ray that misses the box has t_far <= t_near.
    """
    lo = origins.new_tensor(box_min)
    hi = origins.new_tensor(box_max)
    # Replace exact zeros so the division is finite; such rays are parallel to the slab.
    safe = torch.where(dirs.abs() < 1e-12, torch.full_like(dirs, 1e-12), dirs)
    t0 = (lo - origins) / safe
    t1 = (hi - origins) / safe
    t_near = torch.minimum(t0, t1).amax(dim=-1).clamp(min=near)
    t_far = torch.maximum(t0, t1).amin(dim=-1)
    return t_near, t_far


def point_voxel_grid(points: Tensor, range_min, voxel_size: float, shape) -> Tensor:
    """(X, Y, Z) bool: the voxels holding at least one of ``points`` (P, 3) (those outside are dropped)."""
    flat, _ = voxel_index(points, range_min, voxel_size, shape)
    grid = torch.zeros(shape[0] * shape[1] * shape[2], dtype=torch.bool, device=points.device)
    grid[flat] = True
    return grid.view(*shape)


def first_occupied_depth(origins: Tensor, dirs: Tensor, depth: Tensor, occupied: Tensor, range_min, range_max,
                         voxel_size: float) -> Tensor:
    """Where each ray first enters a voxel of ``occupied``, by the exact voxel walk
    (``h3o.core.voxel_walk.first_hit``, the traversal RayIoU uses), in units of t.

    Args:
        origins, dirs: (R, 3) rays ``o + t d``; depth: (R,) t of each ray's labelled point (<= 0: none).
        occupied: (X, Y, Z) bool, e.g. the voxels holding the sample's LiDAR points (``lidar_surface``).
    Returns:
        (R,) the t at which the ray crosses into its first occupied voxel (its entry into the grid if
        it starts in one), capped at ``depth``; ``depth`` itself where no voxel before it is occupied;
        0 where there is no label. A volume whose occupied voxels are exactly those holding the
        surface (the Occ3D convention) ends a ray there: a ray grazing the road enters the ground
        layer well before the point.
    """
    t_hit, hit = first_entry(origins, dirs, occupied, range_min, range_max, voxel_size)
    return depth_at_entry(t_hit, hit, depth)


def depth_at_entry(t_hit: Tensor, hit: Tensor, depth: Tensor) -> Tensor:
    """``first_occupied_depth`` from the walk's (R,) ``t_hit`` and ``hit`` (``first_entry``) and the rays' (R,)
    label ``depth``."""
    out = torch.where(hit, torch.minimum(t_hit, depth), depth)
    return torch.where(depth > 0, out, torch.zeros_like(depth))


def entry_voxel_classes(origins: Tensor, dirs: Tensor, depth: Tensor, occupied: Tensor, voxel_class: Tensor, range_min,
                        range_max, voxel_size: float) -> Tensor:
    """(R,) int64: for each ray with a LiDAR depth label (``depth`` > 0), ``voxel_class`` (X * Y * Z,) integer of the
    first voxel of ``occupied`` (X, Y, Z) bool it enters before its labelled point (``first_occupied_depth``'s
    voxel); -1 where the ray has no label, enters none before the point, or that voxel has no class (-1)."""
    t_hit, hit, voxel = first_entry(origins, dirs, occupied, range_min, range_max, voxel_size, with_voxel=True)
    return classes_at_entry(t_hit, hit, voxel, depth, voxel_class)


def classes_at_entry(t_hit: Tensor, hit: Tensor, voxel: Tensor, depth: Tensor, voxel_class: Tensor) -> Tensor:
    """``entry_voxel_classes`` from the walk's (R,) ``t_hit``, ``hit`` and ``voxel`` (``first_entry`` with
    ``with_voxel``), the rays' (R,) label ``depth`` and the (X * Y * Z,) ``voxel_class``."""
    before = hit & (depth > 0) & (t_hit <= depth + 1e-4)  # the point's own voxel is entered by t = depth
    out = torch.full_like(voxel, -1)
    out[before] = voxel_class[voxel[before]].long()
    return out


def first_entry(origins: Tensor, dirs: Tensor, occupied: Tensor, range_min, range_max, voxel_size: float,
                with_voxel: bool = False):
    """(R,) t at which each ray ``o + t d`` (R, 3) first enters a voxel of ``occupied`` (X, Y, Z) inside
    the grid's box, and (R,) bool whether it does before leaving the box (t is inf where not); with
    ``with_voxel`` also (R,) int64 the flat (row-major) index of that voxel, -1 where there is none."""
    lab_dtype = dirs.dtype
    t_near, t_far = ray_box_intersect(origins, dirs, range_min, range_max)
    o, d = origins.double(), dirs.double()
    t_near, t_far = t_near.double().clamp(min=0.0), t_far.double()
    crosses = t_far > t_near
    t_hit = torch.full_like(t_near, float("inf"))
    hit = torch.zeros_like(crosses)
    voxel = torch.full(t_near.shape, -1, dtype=torch.long, device=t_near.device)
    if crosses.any():
        lo = o.new_tensor(range_min)
        size = o.new_tensor(occupied.shape)
        n = d[crosses].norm(dim=-1, keepdim=True)
        start = (o[crosses] + t_near[crosses, None] * d[crosses] - lo) / voxel_size  # voxel units
        start = torch.minimum(start.clamp(min=0.0), size - 1e-9)
        t_in, _, idx, h = first_hit(occupied, start, d[crosses] / n)
        t = t_near[crosses] + t_in * voxel_size / n[:, 0]
        hit[crosses] = h & (t < t_far[crosses])
        t_hit[crosses] = torch.where(hit[crosses], t, torch.full_like(t, float("inf")))
        X, Y, Z = occupied.shape
        flat = (idx[:, 0] * Y + idx[:, 1]) * Z + idx[:, 2]
        voxel[crosses] = torch.where(hit[crosses], flat, torch.full_like(flat, -1))
    if with_voxel:
        return t_hit.to(lab_dtype), hit, voxel
    return t_hit.to(lab_dtype), hit


def fixed_step_samples(t_near: Tensor, t_far: Tensor, step_t: Tensor, max_samples: int, jitter: Tensor | None = None):
    """Sample positions at a fixed step along each ray.

    Args:
        t_near, t_far: (R,) ray extent inside the grid.
        step_t: (R,) step in units of t (metric step / |d|).
        max_samples: M, samples per ray (rays shorter than M steps get masked samples).
        jitter: optional (R,) offsets in [0, 1) of a step (stratified sampling); 0.5 = step centres.
    Returns:
        t: (R, M) sample positions; delta: (R, M) interval lengths (step_t, 0 for masked samples);
        valid: (R, M) bool, the sample lies inside [t_near, t_far).
    """
    i = torch.arange(max_samples, device=t_near.device, dtype=t_near.dtype)
    off = jitter if jitter is not None else torch.full_like(t_near, 0.5)
    t = t_near[:, None] + (i[None, :] + off[:, None]) * step_t[:, None]
    valid = t < t_far[:, None]
    delta = torch.where(valid, step_t[:, None].expand_as(t), torch.zeros_like(t))
    return t, delta, valid


def points_to_grid_coords(points: Tensor, range_min, range_max) -> Tensor:
    """Ego-frame points (..., 3) -> grid_sample coordinates (..., 3) in (z, y, x) order.

    For a volume laid out (B, C, X, Y, Z), grid_sample indexes W with the first coordinate, H with
    the second and D with the third, so the order is reversed. ``align_corners=False``: voxel centres
    map to cell centres.
    """
    lo = points.new_tensor(range_min)
    hi = points.new_tensor(range_max)
    g = (points - lo) / (hi - lo) * 2.0 - 1.0
    return g.flip(-1)


def rays_to_grid_coords(origins: Tensor, dirs: Tensor, range_min, range_max):
    """Rays ``o + t d`` in grid_sample coordinates: ``(o_g, d_g)`` with ``o_g + t d_g`` equal to
    ``points_to_grid_coords(o + t d)`` (the map is affine), so every sample costs one multiply-add.

    Args:
        origins, dirs: (R, 3) ego frame.
    Returns:
        o_g, d_g: (R, 3) in (z, y, x) order.
    """
    span = dirs.new_tensor(range_max) - dirs.new_tensor(range_min)
    return points_to_grid_coords(origins, range_min, range_max), (dirs / span * 2.0).flip(-1)


def ray_points(o_g: Tensor, d_g: Tensor, t: Tensor) -> Tensor:
    """Sample positions ``o_g + t d_g``: (R, 3), (R, 3), (R, M) -> (R, M, 3)."""
    return torch.addcmul(o_g[:, None, :], t[..., None], d_g[:, None, :])


def render_weights(density: Tensor, delta: Tensor):
    """Volume-rendering weights ``w_i = T_i (1 - exp(-tau_i delta_i))``, ``T_i = exp(-sum_{j<i} tau_j delta_j)``.

    Always computed in fp32 or wider, autocast or not: in bf16 (8 bits of mantissa) the running sum
    of optical depth along a ray of a hundred samples, and so the transmittance, would be off by
    percents.

    Args:
        density: (R, M) tau >= 0; delta: (R, M) interval lengths (0 for masked samples).
    Returns:
        weights: (R, M); transmittance_end: (R,) light left after the last sample (sum w = 1 - T_end).
    """
    with torch.autocast(density.device.type, enabled=False):
        wide = torch.promote_types(density.dtype, torch.float32)
        return _render_weights(density.to(wide), delta.to(wide))


def _render_weights(density: Tensor, delta: Tensor):
    sigma_delta = density * delta
    cum = torch.cumsum(sigma_delta, dim=-1)
    excl = torch.cat([torch.zeros_like(cum[:, :1]), cum[:, :-1]], dim=-1)
    T = torch.exp(-excl)
    weights = T * (1.0 - torch.exp(-sigma_delta))
    return weights, torch.exp(-cum[:, -1])


def composite(weights: Tensor, values: Tensor) -> Tensor:
    """Weighted sum over samples: (R, M) weights, (R, M, C) values -> (R, C).

    In fp32 or wider under autocast too: in bf16 the rendered depth (a sum of ~100 weights times
    depths of up to ~40 m) would be off by about 0.2 %, the size of what the depth loss resolves.
    """
    with torch.autocast(weights.device.type, enabled=False):
        wide = torch.promote_types(torch.promote_types(weights.dtype, values.dtype), torch.float32)
        return torch.einsum("rm,rmc->rc", weights.to(wide), values.to(wide))


def distortion_loss(weights: Tensor, t: Tensor, delta: Tensor) -> Tensor:
    """mip-NeRF 360 distortion loss per ray, O(M) form.

    ``L = sum_ij w_i w_j |t_i - t_j| + 1/3 sum_i w_i^2 delta_i`` with t the interval midpoints.
    Uses ``sum_ij w_i w_j |t_i - t_j| = 2 sum_i w_i (t_i W_{<i} - S_{<i})`` with exclusive prefix
    sums ``W_{<i} = sum_{j<i} w_j`` and ``S_{<i} = sum_{j<i} w_j t_j`` (t increasing along the ray).

    Args:
        weights, t, delta: (R, M).
    Returns:
        (R,) loss per ray (metres, since t is metric depth).
    """
    w_cum = torch.cumsum(weights, dim=-1) - weights
    wt_cum = torch.cumsum(weights * t, dim=-1) - weights * t
    inter = 2.0 * (weights * (t * w_cum - wt_cum)).sum(dim=-1)
    intra = (weights.square() * delta).sum(dim=-1) / 3.0
    return inter + intra


@dataclass
class RaySamples:
    """Samples of a bundle of R rays belonging to one batch element.

    Attributes:
        t: (R, M) camera-z depth of each sample; delta: (R, M) intervals in t units;
        valid: (R, M); points: (R, M, 3) sample positions in grid_sample coordinates
        (``points_to_grid_coords`` of the ego-frame positions); weights: (R, M) rendering weights;
        transmittance_end: (R,); t_far: (R,) where each ray leaves the grid; optical: (R, M) each sample's
        optical depth ``tau_i delta_i`` (metric), whose sum before a sample is ``-ln T`` there (None where not kept).
    """

    t: Tensor
    delta: Tensor
    valid: Tensor
    points: Tensor
    weights: Tensor
    transmittance_end: Tensor
    t_far: Tensor
    optical: Tensor | None = None


def voxel_span(origins: Tensor, dirs: Tensor, voxel: Tensor, range_min, voxel_size: float, shape) -> tuple[Tensor, Tensor]:
    """(t_in, t_out), each (R,): where each ray ``o + t d`` (R, 3) enters and leaves the voxel of flat (row-major X, Y, Z)
    index ``voxel`` (R,) int64 of a grid of ``shape`` starting at ``range_min`` (the slab test against that voxel's box;
    a ray is assumed to cross it)."""
    X, Y, Z = shape
    v = voxel.clamp(min=0)
    ijk = torch.stack([v // (Y * Z), (v // Z) % Y, v % Z], dim=-1).to(origins.dtype)
    lo = origins.new_tensor(range_min) + ijk * voxel_size
    safe = torch.where(dirs.abs() < 1e-12, torch.full_like(dirs, 1e-12), dirs)
    t0, t1 = (lo - origins) / safe, (lo + voxel_size - origins) / safe
    return torch.minimum(t0, t1).amax(dim=-1), torch.maximum(t0, t1).amin(dim=-1)


def voxel_exit(origins: Tensor, dirs: Tensor, voxel: Tensor, range_min, voxel_size: float, shape) -> Tensor:
    """(R,) t at which each ray leaves the voxel ``voxel`` (``voxel_span``'s ``t_out``)."""
    return voxel_span(origins, dirs, voxel, range_min, voxel_size, shape)[1]


WINDOWS = ("point", "entry")
"""Where a label ray's surface lies along it (``label_windows``): 'point', the voxel holding its LiDAR return;
'entry', the first voxel of the sample's LiDAR surface it enters (``first_occupied_depth``'s)."""


def label_windows(origins: Tensor, dirs: Tensor, t_hit: Tensor, hit: Tensor, voxel: Tensor, depth: Tensor, t_far: Tensor,
                  range_min, voxel_size: float, shape) -> Tensor:
    """(R, 4) where each label ray's surface lies along it, in units of t: ``[t_in, t_out)`` of its entry voxel
    (columns 0-1) and of its point's voxel (columns 2-3).

    Args:
        origins, dirs: (R, 3) the rays; t_hit, hit, voxel: (R,) the walk to the sample's LiDAR surface (``first_entry``
            with ``with_voxel``); depth: (R,) LiDAR camera-z metres (< 0 sky, 0 none); t_far: (R,) where the rays leave
            the grid; range_min, voxel_size, shape: the grid.
    Returns:
        per ray and kind: a point inside the grid: that voxel's span (the entry kind: where the ray enters a surface
        voxel by its point; the line of sight before it is free); a free-space ray (a sky pixel, or a point beyond
        where the ray leaves the grid): ``[inf, inf)``, every sample free; no label, or (entry) no surface voxel entered
        by the point: ``[nan, nan)``, unsupervised.
    """
    inside = (depth > 0) & (depth <= t_far)
    free = (depth < 0) | (depth > t_far)
    nan, inf = torch.full_like(depth, float("nan")), torch.full_like(depth, float("inf"))
    entry = inside & hit & (t_hit <= depth + 1e-4)
    e_in = torch.where(entry, t_hit, torch.where(free, inf, nan))
    e_out = torch.where(entry, voxel_exit(origins, dirs, voxel, range_min, voxel_size, shape), e_in)
    point = origins + depth.clamp(min=0)[:, None] * dirs
    flat, ok = voxel_index(point, range_min, voxel_size, shape)
    pvox = torch.full_like(voxel, -1)
    pvox[ok] = flat
    p_in, p_out = voxel_span(origins, dirs, pvox, range_min, voxel_size, shape)
    at = inside & ok
    p_in = torch.where(at, p_in.clamp(max=depth), torch.where(free, inf, nan))
    p_out = torch.where(at, torch.maximum(p_out, depth), p_in)
    return torch.stack([e_in, e_out, p_in, p_out], dim=-1)
