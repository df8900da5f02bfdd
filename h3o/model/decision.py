"""From occupancy logits to one class per voxel: the decision rule of every score, prediction and picture."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class DecisionConfig:
    """How a voxel's class is chosen from its logits (no effect on training or on the weights: a
    checkpoint can be scored under either rule)."""

    rule: str = "argmax"
    """'argmax' over all classes, free included (what the 3D cross-entropy trains), or 'occupancy'
    (RenderOcc's way for rendered supervision): a voxel is occupied when its probability of free is
    below ``free_threshold``, and then takes the most likely non-free class. The probability of free
    is the softmax of the logits after the class weights' logit adjustment: under
    ``density_from: occupancy`` the one the renderer's density is made of; under ``density_from:
    features`` the density has its own head and this is the classifier's alone. Without 3D labels a volume that renders the
    right depth can keep p_free above every single class's probability at its surface voxels (18
    classes share the rest): argmax then calls them free, 'occupancy' does not."""
    free_threshold: float = 0.5
    """'occupancy' rule: occupied where p_free < this."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        if self.rule not in ("argmax", "occupancy"):
            raise ValueError(f"rule must be 'argmax' or 'occupancy', got {self.rule!r}")
        if not 0.0 < self.free_threshold < 1.0:
            raise ValueError(f"free_threshold must lie in (0, 1), got {self.free_threshold}")


def decide(logits: Tensor, free_id: int, cfg: DecisionConfig, class_weights: Tensor | None = None) -> Tensor:
    """Class ids (B, X, Y, Z) int64 of logits (B, K, X, Y, Z) under ``cfg`` (``class_weights`` (K,):
    the model's, for the 'occupancy' rule's logit adjustment)."""
    if cfg.rule == "argmax":
        return logits.argmax(1)
    z = logits.float()
    if class_weights is not None:
        z = z - torch.log(class_weights.to(z)).view(1, -1, 1, 1, 1)
    # log p_free < log t  <=>  z_free - logsumexp(z) < log t
    occupied = (z[:, free_id] - torch.logsumexp(z, dim=1)) < math.log(cfg.free_threshold)
    things = logits.index_fill(1, torch.tensor([free_id], device=logits.device), float("-inf")).argmax(1)
    return torch.where(occupied, things, torch.full_like(things, free_id))
