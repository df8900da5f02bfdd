"""An exponential moving average of the trained weights (``optim.ema_decay``): the weights a validation
scores and a checkpoint's inference uses, while training goes on with the live ones.

After optimiser update ``n`` (0-based) every averaged tensor moves ``a <- a + (1 - d_n) (w - a)`` towards its
live value ``w``, with ``d_n = min(decay, (1 + n) / (10 + n))``: the warm-up keeps the first updates from
being averaged with the random start at full weight. The floating-point parameters and buffers (BatchNorm
statistics) are averaged; integer buffers (BatchNorm's batch counter) are not. Torch only.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def decay_at(decay: float, updates: int) -> float:
    """The decay applied after update ``updates`` (0-based): ``min(decay, (1 + updates) / (10 + updates))``."""
    return min(decay, (1.0 + updates) / (10.0 + updates))


def averaged_tensors(modules: dict[str, nn.Module | None]) -> list[tuple[str, Tensor]]:
    """The (name, tensor) pairs an average follows: every floating-point parameter and persistent buffer of
    each module (``name`` -> module; None is skipped), named ``<name>.<its name>`` as in a state_dict, in the
    modules' own order. Non-persistent buffers are constants the module rebuilds (e.g. reference points)."""
    out = []
    for prefix, module in modules.items():
        if module is None:
            continue
        for sub_name, sub in module.named_modules():
            stem = f"{prefix}.{sub_name}." if sub_name else f"{prefix}."
            for name, t in sub._parameters.items():
                if t is not None and t.is_floating_point():
                    out.append((stem + name, t))
            for name, t in sub._buffers.items():
                if t is not None and t.is_floating_point() and name not in sub._non_persistent_buffers_set:
                    out.append((stem + name, t))
    return out


AVERAGE_PREFIX = "weight_average."
"""The state_dict prefix of the average's buffers: a ``WeightAverage`` is a module's ``weight_average``."""


def average_key(i: int) -> str:
    """The state_dict key of the ``i``-th averaged tensor."""
    return f"{AVERAGE_PREFIX}w{i}"


class WeightAverage(nn.Module):
    """Averaged copies of tensors (buffers ``w0, w1, ...``, so a checkpoint's ``state_dict`` holds them and
    no optimiser sees them); ``names`` says whose copy each is. Its owner keeps it as ``weight_average``
    (``AVERAGE_PREFIX``)."""

    def __init__(self, sources: list[tuple[str, Tensor]]):
        super().__init__()
        self.names = [n for n, _ in sources]
        for i, (_, t) in enumerate(sources):
            self.register_buffer(f"w{i}", t.detach().clone())

    def tensors(self) -> list[Tensor]:
        return [getattr(self, f"w{i}") for i in range(len(self.names))]


@torch.no_grad()
def update_average(average: list[Tensor], live: list[Tensor], decay: float) -> None:
    """``a <- decay * a + (1 - decay) * w`` for each pair, in place."""
    torch._foreach_lerp_(average, [w.detach().to(a.dtype) for a, w in zip(average, live)], 1.0 - decay)


@torch.no_grad()
def swap_tensors(a: list[Tensor], b: list[Tensor]) -> None:
    """Exchange the values of each pair of same-shaped tensors, in place."""
    for x, y in zip(a, b):
        tmp = x.clone()
        x.copy_(y)
        y.copy_(tmp)
