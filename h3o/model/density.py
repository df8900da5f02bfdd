"""The volume density the renderer integrates (``model.renderer.density_from``): a softplus of a density
head's output (``features``), or the occupied probability of the occupancy logits (``occupancy``)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def at_least_fp32(x: Tensor) -> Tensor:
    """``x`` in fp32 when it is in a lower precision (bf16/fp16 under autocast), else unchanged."""
    return x.to(torch.promote_types(x.dtype, torch.float32))


def softplus_density(x: Tensor, shift: float = 0.0) -> Tensor:
    """Non-negative density ``softplus(x + shift)``."""
    return F.softplus(x + shift)


def occupancy_density(logits: Tensor, free_id: int, voxel_size: float, class_weights: Tensor | None = None) -> Tensor:
    """Density from occupancy logits: ``tau = -ln softmax(logits)[free] / voxel_size`` (per metre).

    A ray crossing one voxel (length ``voxel_size``) keeps ``exp(-tau * voxel_size) = p_free`` of its
    light: the voxel's opacity is its occupied probability.

    Args:
        logits: (B, K, X, Y, Z).
        class_weights: optional (K,) weights the logits were trained with (class-weighted CE): the
            softmax is taken of ``logits - ln w``, which undoes the weights' tilt of the posterior.
    Returns:
        (B, 1, X, Y, Z) in fp32 or wider.
    """
    lg = at_least_fp32(logits)
    if class_weights is not None:
        lg = lg - class_weights.to(lg).log().view(1, -1, *([1] * (lg.dim() - 2)))
    return (lg.logsumexp(dim=1, keepdim=True) - lg[:, free_id : free_id + 1]) / voxel_size


def start_nearly_empty(density_bias: Tensor | None, classifier_bias: Tensor | None, initial_density: float, voxel_size: float,
                       free_id: int | None, class_weights: Tensor | None = None) -> None:
    """Set the biases that make an untrained volume's density ``initial_density`` (per metre) where the
    features are zero (``model.renderer.initial_density``), in place.

    Args:
        density_bias: (1,) bias of the density head (``density_from: features``): softplus^-1 of the density.
        classifier_bias: (K,) bias of the occupancy classifier (``density_from: occupancy``): 0 for every
            class but free, whose bias makes the free probability of the logits adjusted by ``class_weights``
            (``occupancy_density``) equal ``exp(-initial_density * voxel_size)``.
    """
    if initial_density <= 0:
        return
    with torch.no_grad():
        if density_bias is not None:
            density_bias.fill_(math.log(math.expm1(initial_density)))
        if classifier_bias is not None:
            K = classifier_bias.numel()
            w = torch.ones(K, dtype=torch.float64) if class_weights is None else class_weights.detach().double().cpu()
            p = math.exp(-initial_density * voxel_size)
            others = torch.cat([w[:free_id], w[free_id + 1:]])
            b = math.log(w[free_id]) + math.log(p / (1.0 - p)) + float(torch.logsumexp(-others.log(), 0))
            classifier_bias.zero_()
            classifier_bias[free_id] = b
