"""Rendered surface normals: an MLP maps features sampled at 3D points to unit vectors."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from h3o.core.geometry import full_precision
from h3o.data.aux_labels import NORMAL_LABELS, LabelSpec
from h3o.metrics.reconstruction import NormalScores, normals_results, update_normals
from h3o.model.heads.base import AuxHead, LossContext, RayFields
from h3o.model.losses import normal_loss
from h3o.model.raymarch import composite


@dataclass
class NormalHeadConfig:
    """Normal renderer."""

    enabled: bool = True
    """Render normals and add their loss."""
    weight: float = 0.05
    """Loss weight lambda_n (paper: 0.05)."""
    hidden: int = 64
    """Hidden width of the normal MLP."""
    top_k: int = 8
    """Evaluate the MLP only at the k samples of largest weight per ray (0 = all samples).
    Because the result is normalised, dropping samples of negligible weight changes it little."""
    angular_weight: float = 1.0
    """Weight of the angular term (1 - cos)."""
    l1_weight: float = 1.0
    """Weight of the L1 term."""

    def build(self, feat_channels: int, num_classes: int) -> "NormalHead":
        return NormalHead(self, feat_channels)

    def label_spec(self) -> LabelSpec:
        """The spec of the head's labels, without building it (for the data side)."""
        return NormalHead.labels


class NormalHead(AuxHead):
    labels = NORMAL_LABELS

    def __init__(self, cfg: NormalHeadConfig, feat_channels: int):
        super().__init__(cfg.weight)
        self.cfg = cfg
        self.mlp = nn.Sequential(
            nn.Linear(feat_channels, cfg.hidden), nn.ReLU(inplace=True), nn.Linear(cfg.hidden, 3)
        )

    def prepare(self, feats: Tensor) -> Tensor:
        return feats

    def render(self, fields: RayFields, volume: Tensor | None) -> Tensor:
        w = fields.samples.weights
        R, M = w.shape
        k = self.cfg.top_k
        if 0 < k < M:
            idx = w.detach().topk(k, dim=-1).indices  # (R, k)
            w = w.gather(1, idx)
        else:
            idx = torch.arange(M, device=w.device).expand(R, M)
        feats = fields.sample_at(volume, torch.arange(R, device=w.device)[:, None].expand_as(idx), idx)  # (R, S, C)
        n = F.normalize(self.mlp(feats), dim=-1)
        n_ego = F.normalize(composite(w, n), dim=-1, eps=1e-6)
        with full_precision(n_ego.device.type):  # the composite's fp32, not autocast's bf16 einsum
            return torch.einsum("rji,rj->ri", fields.cam_rot, n_ego)  # R^T n: ego -> camera frame

    def loss(self, rendered: Tensor, target: Tensor, ctx: LossContext | None = None) -> Tensor:
        valid = (target != 0).any(dim=-1)
        if ctx is not None:
            valid = ctx.mask(valid)
        return normal_loss(rendered, target, valid, self.cfg.angular_weight, self.cfg.l1_weight, ctx.weight if ctx is not None else None)

    def score_metric(self, num_classes: int, free_id: int) -> NormalScores:
        return NormalScores()

    def update_score(self, metric: NormalScores, rendered: Tensor, labels: Tensor) -> None:
        update_normals(metric, rendered, labels)

    def score_results(self, metric: NormalScores) -> dict[str, float]:
        return normals_results(metric)
