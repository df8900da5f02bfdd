"""Voxel lifter: project voxel centres into every camera, sample features bilinearly, average over views."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from h3o.core.geometry import full_precision, pixel_to_grid_sample, project_points, voxel_centres
from h3o.model.sampling import sparse_rows_product

SAMPLERS = ("auto", "stencil", "grid_sample")


def masked_view_mean(samples: Tensor, valid: Tensor):
    """Mean over the views that see a point.

    Args:
        samples: (B, N, C, P) features per view; valid: (B, N, P) bool.
    Returns:
        mean: (B, C, P), zero where no view sees the point; count: (B, P) number of views.
    """
    w = valid.to(samples.dtype)
    count = w.sum(dim=1)
    with full_precision(samples.device.type):  # autocast would run the einsum (a bmm) in bf16
        total = torch.einsum("bncp,bnp->bcp", samples, w)
    return total / count.clamp(min=1.0).unsqueeze(1), count


def lift_features(
    features: Tensor,
    cam2ego: Tensor,
    intrinsics: Tensor,
    points: Tensor,
    chunk: int = 0,
    sparse: bool = False,
    stencil: bool = False,
):
    """Lift multi-camera features onto 3D points by projection and a masked mean over cameras.

    Args:
        features: (B, N, C, h, w) image features; ``intrinsics`` must be at this (h, w) resolution.
        cam2ego: (B, N, 4, 4); intrinsics: (B, N, 3, 3).
        points: (P, 3) ego-frame points (voxel centres).
        chunk: points per chunk (0 = all at once); bounds the (B, N, C, chunk) temporary.
        sparse: sample only the (camera, point) pairs where the point is visible (see
            ``sample_visible_pairs``) instead of every camera for every point; same result.
        stencil: with ``sparse``, compute the visible pairs' bilinear reads and the view mean as one sparse
            matrix product (``sample_visible_pairs_stencil``) instead of ``F.grid_sample``; same result.
        Under autocast the projection runs in the points' precision (fp32 at least, via the Lifter).
    Returns:
        volume: (B, C, P) averaged features; count: (B, P) cameras that see each point.
    """
    B, N, C, h, w = features.shape
    if cam2ego.shape[:2] != (B, N) or intrinsics.shape[:2] != (B, N):
        raise ValueError(
            f"lift_features: features are for (B, N) = {(B, N)} but cam2ego is "
            f"{tuple(cam2ego.shape)} and intrinsics {tuple(intrinsics.shape)}"
        )
    flat = features.reshape(B * N, C, h, w)
    P = points.shape[0]
    step = P if chunk <= 0 else chunk
    if sparse and features.device.type != "meta":  # (the visible pairs depend on the data)
        pairs = [visible_pairs(points[s : s + step], cam2ego, intrinsics, (h, w), offset=s) for s in range(0, P, step)]
        b, n, p, pix = (torch.cat(x) for x in zip(*pairs))
        sample = sample_visible_pairs_stencil if stencil else sample_visible_pairs
        return sample(features, b, n, p, pix, P)
    # dense: (B, P, C) buffers written chunk by chunk (no concatenation), returned as (B, C, P) views.
    # Positions, features and buffers in the wider of the features' and the points' precision (fp32
    # for bf16 features: in bf16 a normalised coordinate is only good to 1/512 of the half-width);
    # grid_sample reads the features in that precision, as autocast runs it anyway
    dt = torch.promote_types(features.dtype, points.dtype)
    flat = flat.to(dt)
    total = features.new_zeros(B, P, C, dtype=dt)
    count = features.new_zeros(B, P, dtype=dt)
    for s in range(0, P, step):
        uv, valid = _project(points[s : s + step], cam2ego, intrinsics, (h, w))  # (B, N, p, 2), (B, N, p)
        grid = pixel_to_grid_sample(uv, (h, w)).to(dt).reshape(B * N, 1, -1, 2)
        # border padding: a point inside the valid half-pixel margin reads the edge pixel, not a blend with 0
        samp = F.grid_sample(flat, grid, mode="bilinear", padding_mode="border", align_corners=False)
        mean, cnt = masked_view_mean(samp.view(B, N, C, -1), valid)
        if step == P:
            return mean, cnt
        total[:, s : s + step] = mean.transpose(1, 2)
        count[:, s : s + step] = cnt
    return total.transpose(1, 2), count


def _project(points: Tensor, cam2ego: Tensor, intrinsics: Tensor, size):
    B = cam2ego.shape[0]
    # (B, p, 3), not (p, 3): the same values, but batch dims that match cam2ego's in the einsums,
    # which ONNX Einsum needs (it does not broadcast an ellipsis of different rank)
    with full_precision(cam2ego.device.type):
        return project_points(points.expand(B, -1, -1), cam2ego, intrinsics, size)


def visible_pairs(points: Tensor, cam2ego: Tensor, intrinsics: Tensor, size, offset: int = 0):
    """The (batch, camera, point) triples where a point is visible, with its pixel.

    Args:
        points: (p, 3); cam2ego: (B, N, 4, 4); intrinsics: (B, N, 3, 3) for an image of ``size``.
        offset: added to the point indices (for chunks of a larger point set).
    Returns:
        b, n, p: (Q,) int64 indices; pix: (Q, 2) pixel coordinates.
    """
    uv, valid = _project(points, cam2ego, intrinsics, size)
    b, n, p = valid.nonzero(as_tuple=True)
    return b, n, p + offset, uv[b, n, p]


def sample_visible_pairs(features: Tensor, b: Tensor, n: Tensor, p: Tensor, pix: Tensor, num_points: int):
    """Masked view mean from the visible (camera, point) pairs only.

    All B*N feature maps are laid side by side along the width and sampled in one ``grid_sample``
    call at the visible pairs; pixel coordinates are clamped inside their own map first, which is
    what border padding does, so the result equals the dense path. A voxel is seen by about 1.1 of
    the six nuScenes cameras, so this samples about 5x fewer pairs than the dense path.

    Args:
        features: (B, N, C, h, w); b, n, p, pix: from ``visible_pairs``; num_points: P.
    Returns:
        mean: (B, C, P) (a transposed view of a (B, P, C) buffer); count: (B, P).
    """
    B, N, C, h, w = features.shape
    # positions in the projection's precision (at least fp32), never the features': in bf16 the tiled
    # x coordinate (up to B*N*w) would be good to only 1-2 pixels
    pix = pix.to(torch.promote_types(pix.dtype, features.dtype))
    W = B * N * w
    x = (pix[:, 0].clamp(0, w - 1) + ((b * N + n) * w).to(pix.dtype) + 0.5) * (2.0 / W) - 1.0
    y = (pix[:, 1].clamp(0, h - 1) + 0.5) * (2.0 / h) - 1.0
    grid = torch.stack([x, y], dim=-1).view(1, 1, -1, 2)
    tiled = features.permute(2, 3, 0, 1, 4).reshape(1, C, h, W).to(pix.dtype)  # (C, h, [B, N, w])
    samp = F.grid_sample(tiled, grid, mode="bilinear", padding_mode="border", align_corners=False).view(C, -1)
    target = b * num_points + p
    # samp's dtype, not the features': autocast runs grid_sample in fp32
    total = samp.new_zeros(B * num_points, C).index_add_(0, target, samp.t())
    count = samp.new_zeros(B * num_points).index_add_(0, target, torch.ones_like(target, dtype=samp.dtype))
    mean = total / count.clamp(min=1.0).unsqueeze(1)
    return mean.view(B, num_points, C).transpose(1, 2), count.view(B, num_points)


def sample_visible_pairs_stencil(features: Tensor, b: Tensor, n: Tensor, p: Tensor, pix: Tensor, num_points: int):
    """``sample_visible_pairs`` as one sparse matrix product: the lifted volume is linear in the features,
    ``(B*P, C) = A @ (B*N*h*w, C)``, where a voxel's row of A holds the 4 bilinear weights of each camera that
    sees it, divided by that number of cameras. Forward, a sparse x dense product; backward, its transpose
    (``h3o.model.sampling.sparse_rows_product``), instead of ``grid_sample``'s backward, a scalar loop on one
    CPU thread. The pixel clamp and the weights are those of ``grid_sample(bilinear, border,
    align_corners=False)`` at the same positions, so the values are equal up to float rounding. The
    positions carry no gradient (the cameras are inputs, not parameters).

    Args and returns: as ``sample_visible_pairs``.
    """
    B, N, C, h, w = features.shape
    dt = torch.promote_types(pix.dtype, features.dtype)  # at least the projection's precision, as there
    pix = pix.detach().to(dt)
    u, v = pix[:, 0].clamp(0, w - 1), pix[:, 1].clamp(0, h - 1)
    x0, y0 = u.floor(), v.floor()
    fx, fy = u - x0, v - y0
    x0i, y0i = x0.long().clamp_(0, w - 1), y0.long().clamp_(0, h - 1)  # clamped again: NaN still reads inside
    x1i, y1i = (x0i + 1).clamp_(max=w - 1), (y0i + 1).clamp_(max=h - 1)
    top, bottom = ((b * N + n) * h + y0i) * w, ((b * N + n) * h + y1i) * w
    col = torch.stack([top + x0i, top + x1i, bottom + x0i, bottom + x1i], 1)  # (Q, 4) rows of the feature table
    weight = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    target = b * num_points + p
    count = torch.bincount(target, minlength=B * num_points)
    order = torch.argsort(target, stable=True)  # CSR rows in voxel order
    crow = torch.zeros(B * num_points + 1, dtype=torch.int64, device=pix.device)
    torch.cumsum(4 * count, 0, out=crow[1:])
    val = (weight[order] / count[target[order]].to(dt).unsqueeze(1)).reshape(-1)
    # (B, N, C, h, w) -> (B*N*h*w, C) rows: a view of a channels-last backbone output
    table = features.permute(0, 1, 3, 4, 2).reshape(-1, C).to(dt)
    mean = sparse_rows_product(table, crow, col[order].reshape(-1), val, B * num_points)
    return mean.view(B, num_points, C).transpose(1, 2), count.view(B, num_points).to(dt)


@dataclass
class LifterConfig:
    """Projection-and-average 2D->3D lifting."""

    chunk: int = 131072
    """Voxels per projection chunk; bounds memory at B x N x C x chunk floats (0 = no chunking)."""
    append_count: bool = False
    """Append the fraction of cameras seeing each voxel as an extra channel."""
    append_coords: bool = False
    """Append each voxel centre's position, scaled to [-1, 1] over the grid (x, y, z), as three
    channels. The lifted feature is the same at every voxel along a camera ray, and 3x3x3
    convolutions see only their neighbourhood: the position tells the head the height above the
    ground and the distance from the ego vehicle, which the image feature alone does not."""
    sparse: bool = True
    """Sample only visible (camera, voxel) pairs (faster; same values). The ONNX export uses the
    dense path, whose shapes do not depend on the data."""
    sampler: str = "auto"
    """How the sparse path reads the features: 'stencil' (the bilinear reads and the view mean as one
    sparse matrix product, ``sample_visible_pairs_stencil``; on the AVX2 CPU measured its forward and
    backward take less than half the time of grid_sample's, whose backward is a scalar loop on one thread), 'grid_sample'
    (``F.grid_sample``), 'auto' (stencil on CPU, grid_sample elsewhere). The same values up to float
    rounding. A traced graph (the ONNX export, a compiled lifter) reads through grid_sample whatever
    this says."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.core.structured.check_values``)."""
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {self.sampler!r}")


class Lifter(nn.Module):
    """Builds the voxel feature volume (B, C, X, Y, Z) from image features; no parameters."""

    def __init__(self, cfg: LifterConfig, range_min, voxel_size: float, grid_shape):
        super().__init__()
        self.cfg = cfg
        self.grid_shape = tuple(grid_shape)
        self.register_buffer(
            "points", voxel_centres(range_min, voxel_size, grid_shape).reshape(-1, 3), persistent=False
        )
        # voxel centres scaled to [-1, 1] over the grid's extent: (P, 3)
        lo = torch.as_tensor(range_min, dtype=torch.float32)
        span = voxel_size * torch.as_tensor(self.grid_shape, dtype=torch.float32)
        self.register_buffer("coords", (self.points - lo) / span * 2.0 - 1.0, persistent=False)

    @property
    def extra_channels(self) -> int:
        return (1 if self.cfg.append_count else 0) + (3 if self.cfg.append_coords else 0)

    def forward(self, features: Tensor, cam2ego: Tensor, intrinsics: Tensor) -> Tensor:
        """features (B, N, C, h, w), cam2ego (B, N, 4, 4), intrinsics at feature scale (B, N, 3, 3)
        -> volume (B, C [+1 count] [+3 coords], X, Y, Z)."""
        B, N, C = features.shape[:3]
        # a traced graph (ONNX export, torch.compile) reads through grid_sample: a sparse CSR matrix is not
        # an op the exporters or inductor take
        traced = torch.compiler.is_compiling() or torch.jit.is_tracing()
        stencil = not traced and (self.cfg.sampler == "stencil" or (self.cfg.sampler == "auto" and features.device.type == "cpu"))
        points = self.points.to(torch.promote_types(features.dtype, torch.float32))
        vol, count = lift_features(features, cam2ego, intrinsics, points, self.cfg.chunk, self.cfg.sparse, stencil)
        rows = vol.transpose(1, 2)  # (B, P, C), a view of lift_features' (B, P, C) memory
        extra = []
        if self.cfg.append_count:
            extra.append((count / N).unsqueeze(-1))
        if self.cfg.append_coords:
            extra.append(self.coords.to(rows.dtype).unsqueeze(0).expand(B, -1, -1))
        if extra:
            rows = torch.cat([rows, *extra], dim=-1)  # one copy, still (B, P, C') rows
        X, Y, Z = self.grid_shape
        # (B, P, C) -> (B, C, X, Y, Z) in channels_last_3d memory (free for contiguous rows)
        return rows.reshape(B, X, Y, Z, -1).permute(0, 4, 1, 2, 3)
