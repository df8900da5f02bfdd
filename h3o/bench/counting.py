"""MACs and parameters of the inference graph, counted on the meta device (nothing is computed).

``FlopCounterMode`` counts convolutions and matrix products (2 FLOPs per MAC) but not resampling
ops. Those are counted here per call by a dispatch mode, as multiply-accumulates per interpolation
tap: bilinear 2D grid sampling and bilinear resizing read 4 taps per output value, trilinear 3D
grid sampling 8, nearest-neighbour resizing 0 (a copy).
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from h3o.model.net import H3ONet

# aten op name -> taps per output value
_SAMPLING_TAPS = {
    "aten.grid_sampler_2d.default": 4,
    "aten.grid_sampler_3d.default": 8,
    "aten.upsample_bilinear2d.default": 4,
    "aten.upsample_bilinear2d.vec": 4,
    "aten.upsample_trilinear3d.default": 8,
    "aten.upsample_trilinear3d.vec": 8,
}


class SamplingCounter(TorchDispatchMode):
    """Counts the MACs of interpolating ops: taps x output elements, per op name."""

    def __init__(self):
        super().__init__()
        self.macs: dict[str, int] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        taps = _SAMPLING_TAPS.get(str(func))
        if taps is not None:
            first = out[0] if isinstance(out, (tuple, list)) else out
            self.macs[str(func)] = self.macs.get(str(func), 0) + taps * first.numel()
        return out


def count_macs(fn: Callable[[], object]) -> dict:
    """Run ``fn`` (normally on meta tensors) under the counters.

    Returns:
        {"macs_conv": conv + matmul MACs (FlopCounterMode / 2), "macs_sampling": interpolation MACs,
         "macs_sampling_by_op": {aten op: MACs}}.
    """
    sampler = SamplingCounter()
    with FlopCounterMode(display=False) as fc, sampler, torch.no_grad():
        fn()
    return {
        "macs_conv": int(fc.get_total_flops() // 2),
        "macs_sampling": int(sum(sampler.macs.values())),
        "macs_sampling_by_op": dict(sampler.macs),
    }


def model_macs(model_cfg, n_cams: int, image_size: tuple[int, int]) -> dict:
    """MACs of ``H3ONet(model_cfg).features`` at batch 1 for ``n_cams`` images of ``image_size`` (H, W),
    counted on the meta device (the paper-size model costs no memory or time to count)."""
    H, W = image_size
    with torch.device("meta"):
        net = H3ONet(model_cfg).eval()
        images = torch.zeros(1, n_cams, 3, H, W)
        K = torch.eye(3).expand(1, n_cams, 3, 3)
        T = torch.eye(4).expand(1, n_cams, 4, 4)
    return count_macs(lambda: net.features(images, K, T))


def train_step_macs(model_cfg, batch: int, n_cams: int, image_size: tuple[int, int]) -> int:
    """Convolution and matrix-product MACs of one training step's network at ``batch`` samples of ``n_cams``
    images of ``image_size``: the forward pass in training mode and the backward pass of its logits (input
    and weight gradients, as ``FlopCounterMode`` counts ``convolution_backward``), counted on the meta
    device. The renderer and the losses (no convolutions) are not counted. A floor for the step's time is
    this over the machine's matmul rate."""
    H, W = image_size
    with torch.device("meta"):
        net = H3ONet(model_cfg).train()
        images = torch.zeros(batch, n_cams, 3, H, W)
        K = torch.eye(3).expand(batch, n_cams, 3, 3)
        T = torch.eye(4).expand(batch, n_cams, 4, 4)
    return count_train_macs(lambda: net.features(images, K, T)[1])


def count_train_macs(fn: Callable[[], torch.Tensor]) -> int:
    """Convolution and matrix-product MACs of ``fn()`` (normally on meta tensors) and of the backward pass
    of its sum: the gradients of whatever requires one (FlopCounterMode / 2)."""
    with FlopCounterMode(display=False) as fc:
        fn().sum().backward()
    return int(fc.get_total_flops() // 2)


def count_params(module: nn.Module) -> int:
    return int(sum(p.numel() for p in module.parameters()))
