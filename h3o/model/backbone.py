"""Image backbone (timm, features_only) and an FPN neck that fuses the chosen stages into one map."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import timm
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.ops import FeaturePyramidNetwork


@dataclass
class BackboneConfig:
    """Image backbone and FPN neck."""

    name: str = "resnet101"
    """timm model name (resnet101 as in the paper; resnet50, resnet18 for small machines)."""
    out_indices: list[int] = field(default_factory=lambda: [2, 3, 4])
    """Backbone stages fed to the FPN (for ResNets, 2/3/4 = strides 8/16/32)."""
    channels: int = 64
    """C, channels of the fused feature map (and of the voxel volume)."""
    stride: int = 16
    """Output stride of the fused feature map; must be one of the chosen stages' strides."""
    weights: str | None = None
    """Optional local file with a timm/torchvision state dict (never downloaded)."""
    frozen_stages: int = 0
    """Freeze the stem and this many ResNet stages (0 = train everything)."""
    channels_last: bool = True
    """Run the backbone and FPN in channels_last memory format (NHWC): oneDNN's fast convolution
    layout on CPU (fp32 and, more so, bf16 on AMX) and the tensor cores' on GPU. Same values as
    NCHW up to float rounding."""


def load_backbone_weights(model: nn.Module, path: str) -> None:
    """Load a local timm/torchvision-style state dict; reports missing/unexpected keys."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"model.backbone.weights: no such file {p}")
    sd = torch.load(p, map_location="cpu", weights_only=True)
    for key in ("state_dict", "model"):
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
    sd = {k.removeprefix("module.").removeprefix("backbone."): v for k, v in sd.items()}
    if not set(sd) & set(model.state_dict()):
        raise ValueError(f"model.backbone.weights: {p} matches none of the backbone's parameters")
    missing, unexpected = model.load_state_dict(sd, strict=False)
    if missing:
        print(f"[h3o] backbone weights {p}: {len(missing)} missing keys (e.g. {missing[:3]})")
    if unexpected:
        print(f"[h3o] backbone weights {p}: {len(unexpected)} unused keys (e.g. {unexpected[:3]})")


class Backbone(nn.Module):
    """Images (B*N, 3, H, W) -> one feature map (B*N, C, H/stride, W/stride)."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        self.cfg = cfg
        self.body = timm.create_model(cfg.name, pretrained=False, features_only=True, out_indices=tuple(cfg.out_indices))
        if cfg.weights:
            load_backbone_weights(self.body, cfg.weights)
        info = self.body.feature_info
        self.strides = info.reduction()
        if cfg.stride not in self.strides:
            raise ValueError(f"model.backbone.stride={cfg.stride} is not one of the chosen stages' strides {self.strides}")
        self.fpn = FeaturePyramidNetwork(info.channels(), cfg.channels)
        self._freeze(cfg.frozen_stages)
        if cfg.channels_last:
            # the weights too: a channels_last input with NCHW weights makes oneDNN reorder every call
            self.to(memory_format=torch.channels_last)

    def _freeze(self, n: int) -> None:
        if n <= 0:
            return
        names = ["conv1", "bn1"] + [f"layer{i}" for i in range(1, n + 1)]
        for name, p in self.body.named_parameters():
            if any(name.startswith(x) for x in names):
                p.requires_grad_(False)

    def forward(self, images: Tensor) -> Tensor:
        if self.cfg.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        feats = self.body(images)
        pyramid = self.fpn(OrderedDict((str(i), f) for i, f in enumerate(feats)))
        target = list(pyramid.values())[self.strides.index(self.cfg.stride)]
        size = target.shape[-2:]
        out = target
        for f in pyramid.values():
            if f is not target:
                out = out + F.interpolate(f, size=size, mode="bilinear", align_corners=False)
        return out
