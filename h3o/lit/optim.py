"""The optimiser of training: its settings (AdamW with cosine decay), its learning-rate schedule, and the
rebasing of a checkpoint's learning rates on resume. Torch only, so the config schema needs no Lightning."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch

FINAL_LR_FRACTION = 0.01
"""The cosine decays to this fraction of the peak learning rate."""


def lr_factor(step: int, warmup_steps: int, total_steps: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based) as a fraction of the peak: linear warm-up
    ``(step + 1) / warmup_steps`` over the first ``warmup_steps`` steps, then a cosine from 1 down to
    ``FINAL_LR_FRACTION`` at ``total_steps`` (constant after it)."""
    if warmup_steps and step < warmup_steps:
        return (step + 1) / warmup_steps
    p = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return 0.5 * (1.0 + math.cos(math.pi * p)) * (1.0 - FINAL_LR_FRACTION) + FINAL_LR_FRACTION


@dataclass
class OptimConfig:
    """AdamW with cosine decay (paper: lr 2e-4)."""

    lr: float = 2e-4
    """Peak learning rate."""
    weight_decay: float = 0.01
    """AdamW weight decay."""
    backbone_lr_mult: float = 1.0
    """Learning-rate multiplier of the image backbone."""
    warmup_steps: int = 0
    """Linear warm-up steps."""
    grad_clip: float = 35.0
    """Gradient-norm clip (0 = off)."""
    on_nonfinite: str = "raise"
    """What a NaN/Inf loss does: 'raise' (stop, naming the term) or 'skip' (skip the step with a warning)."""
    ema_decay: float = 0.0
    """0: off. Else validations, and every command that loads a checkpoint (evaluate, predict, export, view,
    bench), use an exponential moving average of the weights with this decay per optimiser update
    (``h3o.lit.ema``; e.g. 0.99: the last ~100 updates), while training goes on with the live weights."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        if self.on_nonfinite not in ("raise", "skip"):
            raise ValueError(f"on_nonfinite must be 'raise' or 'skip', got {self.on_nonfinite!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1) (0 = off), got {self.ema_decay}")
        if not self.lr > 0 or self.weight_decay < 0 or self.backbone_lr_mult < 0 or self.grad_clip < 0 or self.warmup_steps < 0:
            raise ValueError("lr must be > 0; weight_decay, backbone_lr_mult, grad_clip and warmup_steps >= 0")


def adamw_with_schedule(backbone_params: list, other_params: list, oc: OptimConfig, total_steps: int) -> dict:
    """Lightning's ``configure_optimizers`` answer: AdamW over two groups (the backbone at
    ``lr * backbone_lr_mult``, then the rest at ``lr``), and ``lr_factor``'s schedule stepped per optimiser step."""
    opt = torch.optim.AdamW(
        [{"params": backbone_params, "lr": oc.lr * oc.backbone_lr_mult}, {"params": other_params, "lr": oc.lr}],
        lr=oc.lr,
        weight_decay=oc.weight_decay,
    )
    sched = torch.optim.lr_scheduler.LambdaLR(opt, functools.partial(lr_factor, warmup_steps=oc.warmup_steps, total_steps=max(1, total_steps)))
    return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def rebase_lrs(checkpoint: dict, oc: OptimConfig) -> None:
    """Rewrite a checkpoint's optimiser and scheduler states in place so that a resume trains with the
    current ``optim.lr`` / ``weight_decay`` (e.g. a saner lr after a divergence): each group's learning
    rate keeps its place in the schedule (its ratio to the old base) on the new base."""
    bases = [oc.lr * oc.backbone_lr_mult, oc.lr]
    for opt in checkpoint.get("optimizer_states", []):
        for g, base in zip(opt.get("param_groups", []), bases):
            old = g.get("initial_lr") or g.get("lr") or base
            g["lr"] = base * (g.get("lr", old) / old if old else 1.0)
            g["initial_lr"] = base
            g["weight_decay"] = oc.weight_decay
    for sch in checkpoint.get("lr_schedulers", []):
        if "base_lrs" in sch:
            old = list(sch["base_lrs"])
            sch["base_lrs"] = bases[: len(old)]
            if "_last_lr" in sch:
                sch["_last_lr"] = [b * (lr / o if o else 1.0) for b, lr, o in zip(bases, sch["_last_lr"], old)]
