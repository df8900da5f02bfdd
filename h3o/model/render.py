"""Differentiable volume rendering along camera rays through a voxel grid (functional core).

Rays are ``p(t) = o + t * d`` with ``d`` scaled so that ``t`` is the camera-z depth of ``p``
(see ``h3o.core.geometry.pixel_rays``). Samples are taken at a fixed metric step ``ratio * voxel_size``
from where the ray enters the grid's box to where it leaves it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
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


def point_voxel_grid(points: Tensor, range_min, voxel_size: float, shape) -> Tensor:
    """(X, Y, Z) bool: the voxels holding at least one of ``points`` (P, 3) (those outside are dropped)."""
    lo = points.new_tensor(range_min)
    idx = torch.floor((points - lo) / voxel_size).long()
    dims = torch.tensor(shape, device=points.device)
    inside = ((idx >= 0) & (idx < dims)).all(-1)
    idx = idx[inside]
    grid = torch.zeros(int(dims.prod()), dtype=torch.bool, device=points.device)
    grid[(idx[:, 0] * shape[1] + idx[:, 1]) * shape[2] + idx[:, 2]] = True
    return grid.view(*shape)


def first_occupied_depth(origins: Tensor, dirs: Tensor, depth: Tensor, occupied: Tensor, range_min, range_max,
                         voxel_size: float, step: float) -> Tensor:
    """Where each ray first enters a voxel of ``occupied``, found at a fixed step (in units of t).

    Args:
        origins, dirs: (R, 3) rays ``o + t d``; depth: (R,) t of each ray's labelled point (<= 0: none).
        occupied: (X, Y, Z) bool, e.g. the voxels holding the sample's LiDAR points (``point_voxel_grid``).
        step: metric sampling step.
    Returns:
        (R,) the t of the first sample inside an occupied voxel, less half a step (about where the ray
        crosses into it), capped at ``depth``; ``depth`` itself where no sample before it is occupied.
        A volume whose occupied voxels are exactly those holding the surface (the Occ3D convention)
        ends a ray there: a ray grazing the road enters the ground layer well before the point.
    """
    t_near, t_far = ray_box_intersect(origins, dirs, range_min, range_max)
    step_t = step / dirs.norm(dim=-1).clamp(min=1e-12)
    span = (torch.minimum(t_far, depth) - t_near).clamp(min=0)
    M = int(torch.ceil((span / step_t).max()).item()) + 1 if len(depth) else 1
    t, _, valid = fixed_step_samples(t_near, torch.minimum(t_far, depth), step_t, M)
    lo = origins.new_tensor(range_min)
    idx = torch.floor((origins[:, None] + t[..., None] * dirs[:, None] - lo) / voxel_size).long()
    dims = torch.tensor(occupied.shape, device=origins.device)
    inside = valid & ((idx >= 0) & (idx < dims)).all(-1)
    flat = (idx[..., 0].clamp(0, dims[0] - 1) * dims[1] + idx[..., 1].clamp(0, dims[1] - 1)) * dims[2] + idx[..., 2].clamp(0, dims[2] - 1)
    hit = inside & occupied.reshape(-1)[flat]
    first = torch.where(hit.any(1), hit.float().argmax(1), torch.full_like(depth, -1, dtype=torch.long))
    t_hit = t.gather(1, first.clamp(min=0).unsqueeze(1)).squeeze(1) - 0.5 * step_t
    out = torch.where(first >= 0, torch.minimum(t_hit.clamp(min=0), depth), depth)
    return torch.where(depth > 0, out, torch.zeros_like(depth))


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


def trilinear_stencil(grid: Tensor, size) -> tuple[Tensor, Tensor]:
    """The 8 voxels and weights that ``F.grid_sample(mode="bilinear", padding_mode="border",
    align_corners=False)`` combines at each point, for a volume (1, C, X, Y, Z) flattened
    channels-last to a table (X*Y*Z, C) (row ``(x*Y + y)*Z + z``, see ``volume_table``).

    Border padding clamps the unnormalised coordinate ``((g + 1) size - 1) / 2`` to [0, size - 1],
    so every corner lies inside the grid: at the upper face the upper corner is the lower one, with
    weight 0. The weights are differentiable with respect to ``grid`` (as grid_sample's are: zero
    gradient where clamped); the indices are clamped too, so no input (even NaN) reads outside.

    Args:
        grid: (P, 3) normalised (z, y, x) coordinates (see ``points_to_grid_coords``).
        size: (X, Y, Z) of the volume.
    Returns:
        index: (8, P) int32 rows of the table, corner k = 4 bx + 2 by + bz (b = 0 lower, 1 upper);
        weight: (8, P) in ``grid``'s dtype, summing to 1 over the corners.
    """
    X, Y, Z = (int(v) for v in size)
    if X * Y * Z >= 2**31:
        raise ValueError(f"trilinear_stencil: a grid of {X}x{Y}x{Z} voxels needs 64-bit indices")
    P = grid.shape[0]
    g = grid.t()
    # Per axis, (2, P) rows of lower / upper corner offsets and weights, then their outer sums and
    # products, all with P innermost: the same ops over (P, 2, 2, 2) (a trailing 2) do not vectorise.
    rows = torch.empty(3, 2, P, dtype=torch.int32, device=grid.device)
    wts = []
    for axis, (n, stride) in enumerate(((Z, 1), (Y, Z), (X, Y * Z))):
        u = ((g[axis] + 1.0) * n - 1.0).mul(0.5).clamp(0.0, n - 1.0)
        lo = u.detach().floor()
        i0 = lo.to(torch.int32).clamp_(0, n - 1)  # clamped again: a NaN coordinate still reads inside
        torch.mul(i0, stride, out=rows[axis, 0])
        torch.add(rows[axis, 0], i0 < n - 1, alpha=stride, out=rows[axis, 1])  # border: upper = lower
        frac = u - lo
        wts.append(torch.stack([1.0 - frac, frac]))
    (rz, ry, rx), (wz, wy, wx) = rows.unbind(0), wts
    index = (rx[:, None, None] + ry[None, :, None] + rz[None, None, :]).view(8, P)
    weight = (wx[:, None, None] * wy[None, :, None] * wz[None, None, :]).view(8, P)
    return index, weight


class _StencilGather(torch.autograd.Function):
    """``out[p] = sum_k weight[k, p] table[index[k, p]]``: (N, C), (8, P), (8, P) -> (P, C).

    One channel: a gather and a sum forward, an ``index_add_`` of the 8 P weighted gradients
    backward. Several channels: forward, one sparse (P x N, 8 non-zeros a row, CSR) times dense
    product; backward, its transpose, which PyTorch has no fast CPU kernel for (its sparse CSR
    transpose sorts; ``index_add_`` of rows costs ~50 ns a row): on CPU scipy's CSR-transpose
    product (one pass over the non-zeros, no sort), elsewhere ``index_add_``. The weights' gradient
    (only when they need one: the points require grad) gathers the corner values. Autocast is off
    inside: the table's dtype is the computation's (the renderer passes fp32 tables).
    """

    @staticmethod
    def forward(ctx, table: Tensor, index: Tensor, weight: Tensor) -> Tensor:
        N, C = table.shape
        P = index.shape[1]
        w = weight.detach().to(table.dtype)
        ctx.rows = N
        with torch.autocast(table.device.type, enabled=False):
            if C == 1:
                ctx.save_for_backward(table if weight.requires_grad else None, index, w)
                return (table.view(-1).index_select(0, index.view(-1)).view(8, P) * w).sum(0).unsqueeze(1)
            rows_index, rows_weight = index.t().contiguous(), w.t().contiguous()  # (P, 8): CSR rows
            ctx.save_for_backward(table if weight.requires_grad else None, index, w, rows_index, rows_weight)
            return _stencil_matrix(rows_index, rows_weight, N) @ table

    @staticmethod
    def backward(ctx, grad: Tensor):
        table, index, w, *rows = ctx.saved_tensors
        grad_table = grad_weight = None
        P, C = grad.shape
        with torch.autocast(grad.device.type, enabled=False):
            grad = grad.contiguous().to(w.dtype)
            if ctx.needs_input_grad[0]:
                if C == 1:
                    grad_table = grad.new_zeros(ctx.rows).index_add_(0, index.view(-1), (w * grad.view(1, P)).view(-1)).unsqueeze(1)
                else:
                    grad_table = _stencil_transpose_product(*rows, grad, ctx.rows)
            if ctx.needs_input_grad[2]:
                corner = table.index_select(0, index.view(-1)).view(8, P, C)
                grad_weight = (corner * grad.unsqueeze(0)).sum(-1)
        return grad_table, None, grad_weight


def _stencil_matrix(index: Tensor, weight: Tensor, rows: int) -> Tensor:
    """The (P, rows) sparse CSR matrix with ``weight[p, k]`` at column ``index[p, k]`` of row p."""
    P = index.shape[0]
    crow = torch.arange(0, 8 * P + 1, 8, dtype=index.dtype, device=index.device)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        return torch.sparse_csr_tensor(crow, index.view(-1), weight.view(-1), (P, rows), check_invariants=False)


def _stencil_transpose_product(index: Tensor, weight: Tensor, grad: Tensor, rows: int, use_scipy: bool | None = None) -> Tensor:
    """``A^T grad`` for the stencil matrix A (P x rows) of (P, 8) ``index`` / ``weight``: (P, C) -> (rows, C).

    use_scipy: None = on CPU for fp32 / fp64 (else ``index_add_``)."""
    P, C = grad.shape
    if use_scipy is None:
        use_scipy = grad.device.type == "cpu" and grad.dtype in (torch.float32, torch.float64)
    if use_scipy:
        # deferred: scipy, only for the CPU backward of the stencil sampler
        import scipy.sparse

        crow = np.arange(0, 8 * P + 1, 8, dtype=np.int32)
        a = scipy.sparse.csr_matrix((weight.view(-1).numpy(), index.view(-1).numpy(), crow), shape=(P, rows))
        return torch.from_numpy(np.ascontiguousarray(a.T @ grad.numpy()))
    src = (weight[:, :, None] * grad[:, None, :]).reshape(-1, C)
    return grad.new_zeros(rows, C).index_add_(0, index.view(-1), src)


class _BatchEntries(torch.autograd.Function):
    """``x.unbind(0)`` as (1, ...) views whose backward pass writes the entries' gradients into one
    tensor laid out like ``x``: autograd's own slice / select backward zero-fills a full-batch
    gradient per entry, in the default contiguous format, which a channels-last gradient then meets
    in strided copies and additions several times slower than same-layout ones."""

    @staticmethod
    def forward(ctx, x: Tensor):
        ctx.set_materialize_grads(False)
        ctx.size, ctx.stride = x.shape, x.stride()
        return tuple(x[b : b + 1] for b in range(x.shape[0]))

    @staticmethod
    def backward(ctx, *grads):
        ref = next((g for g in grads if g is not None), None)
        if ref is None:
            return None
        full = torch.empty_strided(ctx.size, ctx.stride, dtype=ref.dtype, device=ref.device)
        for b, g in enumerate(grads):
            if g is None:
                full[b : b + 1].zero_()
            else:
                full[b : b + 1] = g
        return full


def batch_entries(x: Tensor) -> tuple[Tensor, ...]:
    """(B, ...) -> B views (1, ...); their gradients come back as one tensor in ``x``'s layout."""
    return _BatchEntries.apply(x)


def volume_table(volume: Tensor) -> Tensor:
    """(1, C, X, Y, Z) -> (X*Y*Z, C) channels-last rows (a view when ``volume`` is channels_last_3d)."""
    # no volume[0]: its backward would zero-fill a contiguous (1, C, X, Y, Z) and copy into it
    return volume.permute(0, 2, 3, 4, 1).reshape(-1, volume.shape[1])


def stencil_gather(volume: Tensor, index: Tensor, weight: Tensor) -> Tensor:
    """Trilinear reads of ``volume`` (1, C, X, Y, Z) through a ``trilinear_stencil`` (8, P) computed
    for its size: (P, C). Reading several volumes at the same points shares one stencil."""
    return _StencilGather.apply(volume_table(volume), index, weight)


def sample_stencil(volume: Tensor, grid: Tensor) -> Tensor:
    """``sample_grid`` (trilinear, border padding, align_corners=False) computed as a gather of the 8
    corner rows of the channels-last table (``trilinear_stencil``, ``volume_table``) instead of
    ``F.grid_sample``: equal to it up to float rounding, in values and in the gradients of both
    ``volume`` and ``grid``.

    On CPU, PyTorch's ``grid_sampler_3d`` is a scalar loop, and its backward pass runs on one
    thread per batch entry; here the forward pass is a sparse-dense product and the backward pass
    one pass over the 8 P non-zeros. Pass ``volume`` channels_last_3d (else its table is copied at
    every call).

    Args:
        volume: (1, C, X, Y, Z); grid: (1, P, 3) normalised (z, y, x) coordinates.
    Returns:
        (1, P, C) in ``volume``'s dtype.
    """
    if volume.shape[0] != 1 or grid.shape[0] != 1:
        raise ValueError(f"sample_stencil: one volume and one point set, got volume {tuple(volume.shape)} and grid {tuple(grid.shape)}")
    return stencil_gather(volume, *trilinear_stencil(grid[0], volume.shape[2:])).unsqueeze(0)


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
        transmittance_end: (R,); t_far: (R,) where each ray leaves the grid.
    """

    t: Tensor
    delta: Tensor
    valid: Tensor
    points: Tensor
    weights: Tensor
    transmittance_end: Tensor
    t_far: Tensor
