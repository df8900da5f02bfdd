"""Inference-only folding of batch norms into the convolutions before them.

In eval mode a BatchNorm is an affine map per channel, ``y = (x - mean) / sqrt(var + eps) * g + b``,
so a convolution followed by it equals one convolution with scaled weights and a bias. On CPU in
eager mode every BatchNorm is a separate pass over its activation map: at the paper setting in bf16
they took 18 % of the inference time (docs/EFFICIENCY.md). Folding removes those passes. ONNX
Runtime folds them itself, which is why the exported graph needs no such step.

``fold_batchnorm(module)`` rewrites the module in place: every BatchNorm2d / BatchNorm3d that directly
follows a Conv2d / Conv3d / ConvTranspose3d of its parent is folded into it and replaced by
``nn.Identity``. "Directly follows" is read from the module structure, and only in two patterns
whose forward passes are known to apply the norm right after the convolution:

- consecutive children of an ``nn.Sequential`` (conv, norm);
- sibling attributes named ``conv<k>`` / ``bn<k>`` (the same suffix, possibly empty): torchvision's
  and timm's ResNet blocks and stems, and ``h3o.model.occ_head.ResBlock3d``.

Anything else is left alone. Only for inference: a folded model no longer has norms to train.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

_CONVS = (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d)
_NORMS = (nn.BatchNorm2d, nn.BatchNorm3d)


def _foldable(conv: nn.Module, bn: nn.Module) -> bool:
    return (isinstance(conv, _CONVS) and isinstance(bn, _NORMS) and bn.track_running_stats
            and bn.running_mean is not None and conv.out_channels == bn.num_features)


def _fold(conv: nn.Module, bn: nn.Module) -> nn.Module:
    fused = fuse_conv_bn_eval(conv, bn, transpose=isinstance(conv, (nn.ConvTranspose2d, nn.ConvTranspose3d)))
    # the folded weight in the convolution's own memory format (channels-last stays channels-last)
    w = conv.weight
    fmt = {4: torch.channels_last, 5: torch.channels_last_3d}[w.dim()]
    if w.is_contiguous(memory_format=fmt) and not w.is_contiguous():
        fused.weight.data = fused.weight.data.contiguous(memory_format=fmt)
    return fused


def fold_batchnorm(module: nn.Module) -> int:
    """Fold every foldable (convolution, batch norm) pair of ``module`` in place (see the module
    docstring); returns how many were folded. ``module`` must be in eval mode."""
    if module.training:
        raise ValueError("fold_batchnorm: the module is in training mode; folding is for inference (call .eval() first)")
    folded = 0
    for parent in list(module.modules()):
        if isinstance(parent, nn.Sequential):
            names = list(parent._modules)
            for a, b in zip(names, names[1:]):
                if _foldable(parent._modules[a], parent._modules[b]):
                    parent._modules[a] = _fold(parent._modules[a], parent._modules[b])
                    parent._modules[b] = nn.Identity()
                    folded += 1
            continue
        for name, child in list(parent._modules.items()):
            if not name.startswith("conv"):
                continue
            bn_name = "bn" + name[len("conv"):]
            bn = parent._modules.get(bn_name)
            if bn is not None and _foldable(child, bn):
                parent._modules[name] = _fold(child, bn)
                parent._modules[bn_name] = nn.Identity()
                folded += 1
    return folded
