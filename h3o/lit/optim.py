"""The optimiser's settings (AdamW with cosine decay) and its learning-rate schedule: plain Python, so
the config schema needs no Lightning."""

from __future__ import annotations

import math
from dataclasses import dataclass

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

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        if self.on_nonfinite not in ("raise", "skip"):
            raise ValueError(f"on_nonfinite must be 'raise' or 'skip', got {self.on_nonfinite!r}")
        if not self.lr > 0 or self.weight_decay < 0 or self.backbone_lr_mult < 0 or self.grad_clip < 0 or self.warmup_steps < 0:
            raise ValueError("lr must be > 0; weight_decay, backbone_lr_mult, grad_clip and warmup_steps >= 0")
