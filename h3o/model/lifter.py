"""Voxel lifter: project voxel centres into every camera, sample features bilinearly, average over views."""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from h3o.geometry import pixel_to_grid_sample, project_points, voxel_centres


def masked_view_mean(samples: Tensor, valid: Tensor):
    """Mean over the views that see a point.

    Args:
        samples: (B, N, C, P) features per view; valid: (B, N, P) bool.
    Returns:
        mean: (B, C, P), zero where no view sees the point; count: (B, P) number of views.
    """
    w = valid.to(samples.dtype)
    count = w.sum(dim=1)
    total = torch.einsum("bncp,bnp->bcp", samples, w)
    return total / count.clamp(min=1.0).unsqueeze(1), count


@contextmanager
def _full_precision(device_type: str):
    """Autocast off for the projection: in bf16 a 40 m coordinate is only good to 0.25 m."""
    if device_type in ("cpu", "cuda") and torch.is_autocast_enabled(device_type):
        with torch.autocast(device_type, enabled=False):
            yield
    else:
        yield


def lift_features(
    features: Tensor,
    cam2ego: Tensor,
    intrinsics: Tensor,
    points: Tensor,
    chunk: int = 0,
):
    """Lift multi-camera features onto 3D points by projection and a masked mean over cameras.

    Args:
        features: (B, N, C, h, w) image features; ``intrinsics`` must be at this (h, w) resolution.
        cam2ego: (B, N, 4, 4); intrinsics: (B, N, 3, 3).
        points: (P, 3) ego-frame points (voxel centres).
        chunk: points per chunk (0 = all at once); bounds the (B, N, C, chunk) temporary.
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
    outs, counts = [], []
    for s in range(0, P, step):
        # (B, p, 3), not (p, 3): the same values, but batch dims that match cam2ego's in the einsums,
        # which ONNX Einsum needs (it does not broadcast an ellipsis of different rank)
        pts = points[s : s + step].expand(B, -1, -1)
        with _full_precision(features.device.type):
            uv, valid = project_points(pts, cam2ego, intrinsics, (h, w))  # (B, N, p, 2), (B, N, p)
            grid = pixel_to_grid_sample(uv, (h, w))
        grid = grid.to(flat.dtype).reshape(B * N, 1, -1, 2)
        # border padding: a point inside the valid half-pixel margin reads the edge pixel, not a blend with 0
        samp = F.grid_sample(flat, grid, mode="bilinear", padding_mode="border", align_corners=False)
        mean, cnt = masked_view_mean(samp.view(B, N, C, -1), valid)
        outs.append(mean)
        counts.append(cnt)
    return torch.cat(outs, dim=-1), torch.cat(counts, dim=-1)


@dataclass
class LifterConfig:
    """Projection-and-average 2D->3D lifting."""

    chunk: int = 131072
    """Voxels per projection chunk; bounds memory at B x N x C x chunk floats (0 = no chunking)."""
    append_count: bool = False
    """Append the fraction of cameras seeing each voxel as an extra channel."""


class Lifter(nn.Module):
    """Builds the voxel feature volume (B, C, X, Y, Z) from image features; no parameters."""

    def __init__(self, cfg: LifterConfig, range_min, voxel_size: float, grid_shape):
        super().__init__()
        self.cfg = cfg
        self.grid_shape = tuple(grid_shape)
        self.register_buffer(
            "points", voxel_centres(range_min, voxel_size, grid_shape).reshape(-1, 3), persistent=False
        )

    @property
    def extra_channels(self) -> int:
        return 1 if self.cfg.append_count else 0

    def forward(self, features: Tensor, cam2ego: Tensor, intrinsics: Tensor) -> Tensor:
        """features (B, N, C, h, w), cam2ego (B, N, 4, 4), intrinsics at feature scale (B, N, 3, 3)
        -> volume (B, C [+1], X, Y, Z)."""
        B, N, C = features.shape[:3]
        vol, count = lift_features(features, cam2ego, intrinsics, self.points.to(torch.promote_types(features.dtype, torch.float32)), self.cfg.chunk)
        if self.cfg.append_count:
            vol = torch.cat([vol, (count / N).unsqueeze(1)], dim=1)
        return vol.view(B, vol.shape[1], *self.grid_shape)
