"""Rendered depth: ``D = sum_i w_i t_i`` (t = camera-z depth), L1 against LiDAR depth."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from h3o.data.aux_labels import DEPTH_LABELS, LabelSpec
from h3o.metrics.reconstruction import DepthScores, depth_results, update_depth
from h3o.model.heads.base import AuxHead, LossContext, RayFields
from h3o.model.losses import depth_l1
from h3o.model.raymarch import composite


@dataclass
class DepthHeadConfig:
    """Depth renderer."""

    enabled: bool = True
    """Render depth and add its loss."""
    weight: float = 0.05
    """Loss weight lambda_d (paper: 0.05)."""
    inside_grid_only: bool = True
    """Supervise only labels whose point lies inside the grid (the volume cannot explain the rest)."""
    target: str = "lidar"
    """What the rendered depth is pulled to: 'lidar' (the LiDAR point's depth, the paper's) or
    'voxel_entry' (where the ray first enters a voxel holding one of the sample's LiDAR points, all
    cameras' labels back-projected; ``h3o.model.raymarch.first_occupied_depth``): where a volume with
    exactly the surface voxels occupied, the Occ3D convention, ends the ray. A ray that grazes the
    road crosses into the ground layer (0.8 m thick on the demo grid) metres before its point: with
    'lidar' only a volume whose ground lies a layer too low renders its depth. Validation scores the
    rendered depth against the LiDAR depth either way."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        if self.target not in ("lidar", "voxel_entry"):
            raise ValueError(f"target must be 'lidar' or 'voxel_entry', got {self.target!r}")

    def build(self, feat_channels: int, num_classes: int) -> "DepthHead":
        return DepthHead(self)

    def label_spec(self) -> LabelSpec:
        """The spec of the head's labels, without building it (for the data side)."""
        return DepthHead.labels


class DepthHead(AuxHead):
    labels = DEPTH_LABELS

    def __init__(self, cfg: DepthHeadConfig):
        super().__init__(cfg.weight)
        self.wants_entry_depth = cfg.target == "voxel_entry"  # the renderer computes LossContext.entry_depth
        self.cfg = cfg

    def render(self, fields: RayFields, volume: Tensor | None) -> Tensor:
        s = fields.samples
        depth = composite(s.weights, s.t.unsqueeze(-1)).squeeze(-1)
        return torch.stack([depth, s.t_far], dim=-1)

    def loss(self, rendered: Tensor, target: Tensor, ctx: LossContext | None = None) -> Tensor:
        valid = target > 0 if ctx is None else ctx.mask(target > 0)
        if self.cfg.inside_grid_only:
            valid = valid & (target <= rendered[:, 1])
        if self.cfg.target == "voxel_entry":
            if ctx is None or ctx.entry_depth is None:
                raise ValueError("model.aux.depth.target=voxel_entry needs the rays' voxel entry depths (the renderer's LossContext)")
            target = ctx.entry_depth.to(target.dtype)
        return depth_l1(rendered[:, 0], target, valid)

    def score_metric(self, num_classes: int, free_id: int) -> DepthScores:
        return DepthScores()

    def update_score(self, metric: DepthScores, rendered: Tensor, labels: Tensor) -> None:
        update_depth(metric, rendered, labels, self.cfg.inside_grid_only)

    def score_results(self, metric: DepthScores) -> dict[str, float]:
        return depth_results(metric)
