"""Differentiable volume rendering along camera rays through a voxel grid (functional core).

Rays are ``p(t) = o + t * d`` with ``d`` scaled so that ``t`` is the camera-z depth of ``p``
(see ``h3o.geometry.pixel_rays``). Samples are taken at a fixed metric step ``ratio * voxel_size``
from where the ray enters the grid's box to where it leaves it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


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


def sample_grid(volume: Tensor, grid: Tensor) -> Tensor:
    """Trilinear samples at grid_sample coordinates (see ``points_to_grid_coords``), border padding.

    Args:
        volume: (B, C, X, Y, Z); grid: (B, P, 3) normalised (z, y, x) coordinates.
    Returns:
        (B, P, C).
    """
    B, P, _ = grid.shape
    C = volume.shape[1]
    n = torch.get_num_threads()
    if volume.device.type == "cpu" and B == 1 and n > 1 and C <= 32 and P >= 65536:
        # PyTorch's CPU grid_sample runs one thread per batch entry: split the points over an
        # expanded (not copied) volume so every core works. (Not for many-channel volumes: the
        # backward pass then allocates one gradient volume per split.)
        pad = (-P) % n
        g = torch.cat([grid[0], grid.new_zeros(pad, 3)]) if pad else grid[0]
        out = F.grid_sample(volume.expand(n, -1, -1, -1, -1), g.view(n, -1, 1, 1, 3), mode="bilinear", padding_mode="border", align_corners=False)
        return out.view(n, C, -1).permute(0, 2, 1).reshape(1, -1, C)[:, :P]
    out = F.grid_sample(volume, grid.view(B, P, 1, 1, 3), mode="bilinear", padding_mode="border", align_corners=False)
    return out.view(B, C, P).transpose(1, 2)


def sample_volume(volume: Tensor, points: Tensor, range_min, range_max) -> Tensor:
    """Trilinear samples of a voxel volume at ego-frame points.

    Each voxel's value extends to the grid's faces (border padding), so a constant volume samples
    constant everywhere inside the box; callers only sample inside the box.

    Args:
        volume: (B, C, X, Y, Z).
        points: (B, P, 3) ego-frame points.
    Returns:
        (B, P, C).
    """
    return sample_grid(volume, points_to_grid_coords(points, range_min, range_max))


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
    """Weighted sum over samples: (R, M) weights, (R, M, C) values -> (R, C)."""
    return torch.einsum("rm,rmc->rc", weights, values)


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
        transmittance_end: (R,); t_far: (R,) where each ray leaves the grid.
    """

    t: Tensor
    delta: Tensor
    valid: Tensor
    points: Tensor
    weights: Tensor
    transmittance_end: Tensor
    t_far: Tensor
