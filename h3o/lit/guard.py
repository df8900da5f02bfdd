"""The step guard of training: which batches a step may learn from, decided on every rank together.

A step is skipped on a non-finite loss or BatchNorm statistic (``optim.on_nonfinite: skip``; ``raise``
stops with the way out), and on a 3D-only model when no batch has a 3D label. Under DDP the decision
is collective (one all-reduce), what reached each loss is counted over every rank, and a skipping
rank still backpropagates a zero loss over every parameter, so that every rank's gradient all-reduce
stays matched.
"""

from __future__ import annotations

import torch
from torch import nn

from h3o.lit.checkpoints import all_finite
from h3o.lit.ema import AVERAGE_PREFIX


def world_size() -> int:
    """The number of processes in the default process group (1 without one)."""
    dist = torch.distributed
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def any_rank(device: torch.device, *flags: bool) -> tuple[bool, ...]:
    """Each flag OR-ed over every rank of the process group (one all-reduce)."""
    t = torch.tensor([float(f) for f in flags], device=device)
    torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
    return tuple(bool(v) for v in t.tolist())


def summed_over_ranks(counts: dict) -> dict[str, int]:
    """The integer entries of ``counts`` summed over every rank of the process group (one all-gather of
    small dicts, so a key one rank lacks counts 0 there); this rank's own without a process group.
    Every rank must call it at the same step."""
    mine = {k: v for k, v in counts.items() if isinstance(v, int)}
    n = world_size()
    if n == 1:
        return mine
    gathered: list = [None] * n
    torch.distributed.all_gather_object(gathered, mine)
    total: dict[str, int] = {}
    for c in gathered:
        for k, v in c.items():
            total[k] = total.get(k, 0) + v
    return total


def nonfinite_terms(terms: dict[str, torch.Tensor], module: nn.Module) -> tuple[list[str], list[str]]:
    """(names of the non-finite loss terms, names of the non-finite floating-point buffers of ``module``)."""
    bad = [k for k, v in terms.items() if not torch.isfinite(v)]
    bad_buffers = [k for k, b in module.named_buffers() if b is not None and b.is_floating_point() and not k.startswith(AVERAGE_PREFIX)
                   and not all_finite(b)]
    return bad, bad_buffers


def skip_verdict(device: torch.device, local_bad: bool, unlabelled: bool, distributed: bool) -> tuple[bool, bool]:
    """(skip for a non-finite value, skip for want of 3D labels) of one step: this rank's flags, or
    under DDP the global batch's (any rank non-finite; no rank labelled)."""
    if not distributed:
        return local_bad, unlabelled
    any_bad, any_labelled = any_rank(device, local_bad, not unlabelled)
    return any_bad, not any_labelled


def save_buffers(module: nn.Module) -> dict[str, torch.Tensor]:
    """A copy of every buffer (BatchNorm running statistics change in the forward pass, before the loss is known),
    but the weight average's (``h3o.lit.ema``): it is updated after a step, from finite weights only, so the
    step guard neither copies nor checks it."""
    return {k: b.detach().clone() for k, b in module.named_buffers() if b is not None and not k.startswith(AVERAGE_PREFIX)}


def restore_buffers(module: nn.Module, saved: dict[str, torch.Tensor]) -> None:
    """Put back the buffers ``save_buffers`` copied, so that a rejected step leaves them (and every later checkpoint) as they were."""
    with torch.no_grad():
        for k, b in module.named_buffers():
            if k in saved:
                b.copy_(saved[k])


def nonfinite_message(bad: list[str], bad_buffers: list[str], local_bad: bool, step: int, tokens) -> str:
    """What was non-finite, where: this rank's terms or buffers, or another rank's loss."""
    if local_bad:
        what = f"non-finite loss term(s) {bad}" if bad else f"non-finite BatchNorm statistics {bad_buffers[:3]}"
    else:
        what = "a non-finite loss on another rank"
    return f"{what} at step {step} (samples {tokens})"


def zero_loss(module: nn.Module, device: torch.device) -> torch.Tensor:
    """A zero loss that reaches every trainable parameter: a rank's backward then fires every DDP
    gradient hook (all-reduced zeros); the optimiser step drops those gradients before the update."""
    return sum((p.sum() * 0.0 for p in module.parameters() if p.requires_grad), torch.zeros((), device=device))
