"""Occupancy head: 3D convolutions on the voxel volume -> per-voxel class logits."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from h3o.model.conv3d import WEIGHT_GRADS, Conv3d


@dataclass
class OccHeadConfig:
    """3D convolutional occupancy head."""

    channels: int = 64
    """Width of the 3D trunk."""
    num_blocks: int = 2
    """Residual blocks (each two 3x3x3 convolutions)."""
    coarse_blocks: int = 0
    """Residual blocks of a second, half-resolution level (0 = none, a single-level trunk): a
    stride-2 convolution to 2C channels, these blocks, a stride-2 transposed convolution back, added
    to the full-resolution features. It doubles the receptive field at little cost, the context that
    tells where along a camera ray the surface is. Needs even grid dimensions."""
    channels_last: bool = True
    """Run the 3D convolutions in channels_last_3d (faster on CPU and on tensor cores)."""
    weight_grad: str = "auto"
    """How training computes the weight gradient of the 3x3x3 convolutions (``h3o.model.conv3d``): 'auto'
    (as 2D weight gradients over depth slices where that is measured faster: fp32 on a CPU of vector level
    AVX2 or below, where oneDNN computes a 3D weight gradient as im2col and a GEMM; PyTorch's own on AVX-512
    CPUs, under bf16 autocast and on GPUs), 'onednn' (PyTorch's own everywhere), 'depth_slices'
    (everywhere). The values are the same up to float rounding."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.core.structured.check_values``)."""
        if self.weight_grad not in WEIGHT_GRADS:
            raise ValueError(f"weight_grad must be one of {WEIGHT_GRADS}, got {self.weight_grad!r}")


class ResBlock3d(nn.Module):
    def __init__(self, c: int, weight_grad: str = "auto"):
        super().__init__()
        self.conv1 = Conv3d(c, c, 3, padding=1, bias=False, weight_grad=weight_grad)
        self.bn1 = nn.BatchNorm3d(c)
        self.conv2 = Conv3d(c, c, 3, padding=1, bias=False, weight_grad=weight_grad)
        self.bn2 = nn.BatchNorm3d(c)
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        y = self.act(self.bn1(self.conv1(x)))
        return self.act(x + self.bn2(self.conv2(y)))


class OccHead(nn.Module):
    """Volume (B, C_in, X, Y, Z) -> (features (B, C, X, Y, Z), logits (B, K, X, Y, Z))."""

    def __init__(self, cfg: OccHeadConfig, in_channels: int, num_classes: int):
        super().__init__()
        self.cfg = cfg
        c, wg = cfg.channels, cfg.weight_grad
        self.stem = nn.Sequential(nn.Conv3d(in_channels, c, 1, bias=False), nn.BatchNorm3d(c), nn.ReLU(inplace=True))
        self.blocks = nn.Sequential(*[ResBlock3d(c, wg) for _ in range(cfg.num_blocks)])
        self.coarse = None
        if cfg.coarse_blocks > 0:
            self.coarse = nn.Sequential(
                Conv3d(c, 2 * c, 3, stride=2, padding=1, bias=False, weight_grad=wg), nn.BatchNorm3d(2 * c), nn.ReLU(inplace=True),
                *[ResBlock3d(2 * c, wg) for _ in range(cfg.coarse_blocks)],
                nn.ConvTranspose3d(2 * c, c, 2, stride=2, bias=False), nn.BatchNorm3d(c),
            )
        self.classifier = nn.Conv3d(c, num_classes, 1)
        if cfg.channels_last:
            # weights in the same layout as the activations: no reorder inside every oneDNN call
            self.to(memory_format=torch.channels_last_3d)

    def forward(self, volume: Tensor):
        if self.cfg.channels_last:
            volume = volume.contiguous(memory_format=torch.channels_last_3d)
        feats = self.blocks(self.stem(volume))
        if self.coarse is not None:
            if any(n % 2 for n in feats.shape[2:]):
                raise ValueError(f"model.occ_head.coarse_blocks needs even grid dimensions, got {tuple(feats.shape[2:])}")
            feats = torch.relu(feats + self.coarse(feats))
        return feats, self.classifier(feats)
