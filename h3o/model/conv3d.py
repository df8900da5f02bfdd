"""A 3D convolution whose weight gradient is computed as a sum of 2D weight gradients over depth slices.

On an AVX2-only CPU, oneDNN (as shipped with PyTorch) has no direct kernel for the weight gradient of a 3D
convolution: it runs it as im2col and a GEMM (``x64:gemm:jit`` in ``ONEDNN_VERBOSE``), which costs about
twice the forward pass, while its 2D weight gradient is a direct kernel (``jit:avx2``). A 3D kernel of depth
``kd`` is ``kd`` 2D kernels over depth-shifted slices:

    dW[:, :, a] = sum over n of dW2d(x[n, :, depth slice a], dy[n]),

with the output depths as the 2D batch. For an input in channels_last_3d memory, ``x[n, :, slice]`` with
depth as the batch is already a channels-last 2D batch, so no slice is copied, and the zero padding in depth
is the slice being shorter. Forward and input gradient are oneDNN's own (direct kernels).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from h3o.core.hardware import avx2_or_below

WEIGHT_GRADS = ("auto", "onednn", "depth_slices")


def depth_sliced_weight_grad(x: Tensor, grad_out: Tensor, weight: Tensor, stride, padding) -> Tensor:
    """The gradient of ``F.conv3d(x, weight, stride=stride, padding=padding)`` (groups 1, dilation 1) with
    respect to ``weight``, as 2D weight gradients over depth slices (see the module docstring).

    Args:
        x: (N, I, D, H, W); grad_out: (N, O, D', H', W'); weight: (O, I, kd, kh, kw) (its values are not
            read, only its shape and layout).
        stride, padding: 3-tuples (depth, height, width).
    Returns:
        (O, I, kd, kh, kw) in ``weight``'s memory layout.
    """
    N, _, D, _, _ = x.shape
    kd = weight.shape[2]
    (sd, sh, sw), (pd, ph, pw) = tuple(stride), tuple(padding)
    Do = grad_out.shape[2]
    out = torch.zeros_like(weight)
    w2 = weight[:, :, 0]  # (O, I, kh, kw): the 2D call's weight argument (shape and layout only)
    for a in range(kd):
        # output depths d whose input depth sd * d + a - pd lies inside [0, D): the others read padding
        lo = max(0, -((a - pd) // sd))
        hi = min(Do, (D - 1 - a + pd) // sd + 1)
        if hi <= lo:
            continue
        start = sd * lo + a - pd
        for n in range(N):
            x2 = x[n, :, start : start + sd * (hi - lo - 1) + 1 : sd].transpose(0, 1)  # (d, I, H, W)
            g2 = grad_out[n, :, lo:hi].transpose(0, 1)  # (d, O, H', W')
            out[:, :, a] += torch.ops.aten.convolution_backward(
                g2, x2, w2, None, [sh, sw], [ph, pw], [1, 1], False, [0, 0], 1, [False, True, False])[1]
    return out


class _Conv3dDepthSliced(torch.autograd.Function):
    """``F.conv3d`` forward and input gradient; the weight gradient from ``depth_sliced_weight_grad``."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor | None, stride, padding) -> Tensor:
        ctx.save_for_backward(x, weight)
        ctx.stride, ctx.padding, ctx.has_bias = tuple(stride), tuple(padding), bias is not None
        return F.conv3d(x, weight, bias, stride, padding)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):
        x, weight = ctx.saved_tensors
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.ops.aten.convolution_backward(
                grad, x, weight, None, list(ctx.stride), list(ctx.padding), [1, 1, 1], False, [0, 0, 0], 1,
                [True, False, False])[0]
        if ctx.needs_input_grad[1]:
            grad_w = depth_sliced_weight_grad(x, grad, weight, ctx.stride, ctx.padding)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_b = grad.sum((0, 2, 3, 4))
        return grad_x, grad_w, grad_b, None, None


def conv3d_depth_sliced(x: Tensor, weight: Tensor, bias: Tensor | None = None, stride=(1, 1, 1), padding=(0, 0, 0)) -> Tensor:
    """``F.conv3d(x, weight, bias, stride, padding)`` (groups 1, dilation 1), whose weight gradient is the sum of
    2D weight gradients over depth slices. x: (N, I, D, H, W); weight: (O, I, kd, kh, kw) -> (N, O, D', H', W')."""
    if x.dim() != 5 or weight.dim() != 5 or x.shape[1] != weight.shape[1]:
        raise ValueError(f"conv3d_depth_sliced: expected x (N, I, D, H, W) and weight (O, I, kd, kh, kw), got "
                         f"{tuple(x.shape)} and {tuple(weight.shape)}")
    return _Conv3dDepthSliced.apply(x, weight, bias, tuple(stride), tuple(padding))


def depth_slices_pay(x: Tensor, avx2_cpu: bool) -> bool:
    """Where the depth-sliced weight gradient is measured faster (``weight_grad: auto``): fp32 on a CPU whose
    vector level is AVX2 or below (``avx2_cpu``: ``avx2_or_below()``), with gradients on and autocast off.
    oneDNN's own path is kept on AVX-512 CPUs, whose oneDNN may have a direct 3D kernel, and under bf16
    autocast: both unmeasured."""
    return (avx2_cpu and x.device.type == "cpu" and x.dtype == torch.float32 and torch.is_grad_enabled()
            and not torch.is_autocast_enabled("cpu"))


class Conv3d(nn.Conv3d):
    """``nn.Conv3d`` (same parameters and state dict) whose training-time weight gradient can come from
    ``depth_sliced_weight_grad``. weight_grad: 'auto' (depth slices where ``depth_slices_pay``), 'onednn'
    (PyTorch's own), 'depth_slices' (on every device and dtype; for tests). Kernels of depth 1, groups,
    dilation and non-zero padding modes always take PyTorch's path."""

    def __init__(self, *args, weight_grad: str = "auto", **kwargs):
        super().__init__(*args, **kwargs)
        if weight_grad not in WEIGHT_GRADS:
            raise ValueError(f"weight_grad must be one of {WEIGHT_GRADS}, got {weight_grad!r}")
        self.weight_grad = weight_grad
        self._sliceable = (self.kernel_size[0] > 1 and self.groups == 1 and self.dilation == (1, 1, 1)
                           and self.padding_mode == "zeros" and not isinstance(self.padding, str))
        self._avx2_cpu = avx2_or_below()  # read once: the process's CPU and oneDNN cap do not change

    def _conv_forward(self, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        use = self._sliceable and self.weight_grad != "onednn" and weight.requires_grad and (
            self.weight_grad == "depth_slices" or depth_slices_pay(x, self._avx2_cpu))
        if use:
            return conv3d_depth_sliced(x, weight, bias, self.stride, self.padding)
        return super()._conv_forward(x, weight, bias)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", weight_grad={self.weight_grad}"
