"""Trilinear sampling of voxel volumes at ray samples: ``sample_grid`` (``F.grid_sample``, split over the CPU
cores), and the stencil sampler, which finds each point's 8 corner voxels and weights once
(``trilinear_stencil``) and gathers every volume of a ray chunk from them, with a custom CPU backward
(a sparse transposed product) that replaces grid_sample's serial scatter. ``snap_to_voxel_centres`` turns
either into nearest-voxel sampling (the renderer's ``interpolation: nearest``).

Coordinates are grid_sample's normalised (z, y, x) (``h3o.model.raymarch.points_to_grid_coords``).
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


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


def snap_to_voxel_centres(grid: Tensor, size) -> Tensor:
    """Normalised (z, y, x) coordinates (..., 3) moved to the centre of the voxel each lies in, for a
    volume of spatial size ``size`` (X, Y, Z): a trilinear read there returns that voxel's value (up to
    float rounding), so the volume is read as piecewise constant, one value per voxel. Voxel ``i`` of an
    axis of ``n`` holds the unnormalised coordinate ``u = ((g + 1) n - 1) / 2`` in ``[i - 0.5, i + 0.5)``;
    a point outside the grid goes to the nearest border voxel, which is what border padding reads there.
    The result carries no gradient to ``grid`` (a piecewise-constant field has none)."""
    X, Y, Z = (int(v) for v in size)
    n = grid.new_tensor([Z, Y, X])
    u = ((grid.detach() + 1.0) * n - 1.0) * 0.5
    k = torch.minimum(torch.floor(u + 0.5).clamp_min(0.0), n - 1.0)
    return (2.0 * k + 1.0) / n - 1.0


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


def _csr_matrix(crow: Tensor, col: Tensor, val: Tensor, shape: tuple[int, int]) -> Tensor:
    """The sparse CSR matrix of ``crow`` (R + 1,), ``col`` (nnz,) and ``val`` (nnz,) of ``shape`` (R, cols)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        return torch.sparse_csr_tensor(crow, col, val, shape, check_invariants=False)


def _csr_transpose_product(crow: Tensor, col: Tensor, val: Tensor, grad: Tensor, cols: int, use_scipy: bool | None = None) -> Tensor:
    """``A^T grad`` for the CSR matrix A (R x cols) of ``crow`` / ``col`` / ``val``: (R, C) -> (cols, C). PyTorch
    has no fast CPU kernel for it (its sparse CSR transpose sorts; ``index_add_`` of rows costs ~50 ns a row):
    on CPU scipy's CSR-transpose product (one pass over the non-zeros, no sort), elsewhere ``index_add_``.

    use_scipy: None = on CPU for fp32 / fp64 (else ``index_add_``)."""
    R, C = grad.shape
    if use_scipy is None:
        use_scipy = grad.device.type == "cpu" and grad.dtype in (torch.float32, torch.float64)
    if use_scipy:
        # deferred: scipy, only for the CPU backward of the sparse products
        import scipy.sparse

        a = scipy.sparse.csr_matrix((val.numpy(), col.numpy(), crow.numpy()), shape=(R, cols))
        return torch.from_numpy(np.ascontiguousarray(a.T @ grad.numpy()))
    row = torch.repeat_interleave(torch.arange(R, device=grad.device), crow.diff().long())
    return grad.new_zeros(cols, C).index_add_(0, col, val.unsqueeze(1) * grad[row])


def _stencil_crow(index: Tensor) -> Tensor:
    """The CSR row offsets of a stencil matrix: 8 non-zeros in each of the P rows of ``index`` (P, 8)."""
    P = index.shape[0]
    return torch.arange(0, 8 * P + 1, 8, dtype=index.dtype, device=index.device)


def _stencil_matrix(index: Tensor, weight: Tensor, rows: int) -> Tensor:
    """The (P, rows) sparse CSR matrix with ``weight[p, k]`` at column ``index[p, k]`` of row p."""
    return _csr_matrix(_stencil_crow(index), index.view(-1), weight.view(-1), (index.shape[0], rows))


def _stencil_transpose_product(index: Tensor, weight: Tensor, grad: Tensor, rows: int, use_scipy: bool | None = None) -> Tensor:
    """``A^T grad`` for the stencil matrix A (P x rows) of (P, 8) ``index`` / ``weight``: (P, C) -> (rows, C)
    (``_csr_transpose_product``)."""
    return _csr_transpose_product(_stencil_crow(index), index.view(-1), weight.view(-1), grad, rows, use_scipy)


class _SparseRowsProduct(torch.autograd.Function):
    """``A @ table`` for a constant CSR matrix A (rows x T) of (crow, col, val): (T, C) -> (rows, C); backward
    ``A^T grad`` (``_csr_transpose_product``). No gradient to A. Autocast is off inside (the table's dtype is
    the product's)."""

    @staticmethod
    def forward(ctx, table: Tensor, crow: Tensor, col: Tensor, val: Tensor, rows: int) -> Tensor:
        val = val.detach().to(table.dtype)
        ctx.save_for_backward(crow, col, val)
        ctx.table_rows = table.shape[0]
        with torch.autocast(table.device.type, enabled=False):
            return _csr_matrix(crow, col, val, (rows, table.shape[0])) @ table

    @staticmethod
    def backward(ctx, grad: Tensor):
        crow, col, val = ctx.saved_tensors
        if not ctx.needs_input_grad[0]:
            return None, None, None, None, None
        grad = grad.contiguous().to(val.dtype)
        return _csr_transpose_product(crow, col, val, grad, ctx.table_rows), None, None, None, None


def sparse_rows_product(table: Tensor, crow: Tensor, col: Tensor, val: Tensor, rows: int) -> Tensor:
    """``A @ table`` for the (rows x T) CSR matrix A of ``crow`` (rows + 1,), ``col`` (nnz,) and ``val`` (nnz,)
    (int64 indices), differentiable in ``table`` (T, C) -> (rows, C)."""
    if crow.shape != (rows + 1,) or col.shape != val.shape:
        raise ValueError(f"sparse_rows_product: crow {tuple(crow.shape)} for {rows} rows, col {tuple(col.shape)}, val {tuple(val.shape)}")
    return _SparseRowsProduct.apply(table, crow, col, val, rows)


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
