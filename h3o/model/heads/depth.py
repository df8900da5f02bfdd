"""Rendered depth: ``D = sum_i w_i t_i (+ T_end t_far)`` (t = camera-z depth), L1 against LiDAR depth, and
free-space rays (sky, LiDAR points beyond the grid) pulled to the grid's far side."""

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
    """Without ``free_rays``: supervise (and score) only labels whose point lies inside the grid (the volume
    cannot explain the rest); false supervises every LiDAR depth. Under ``free_rays`` a point beyond the
    grid is always a free-space ray, so false is refused there."""
    target: str = "lidar"
    """What the rendered depth is pulled to: 'lidar' (the LiDAR point's depth, the paper's) or
    'voxel_entry' (where the ray first enters a voxel holding one of the sample's LiDAR points, all
    cameras' labels back-projected; ``h3o.model.raymarch.first_occupied_depth``): where a volume with
    exactly the surface voxels occupied, the Occ3D convention, ends the ray. A ray that grazes the
    road crosses into the ground layer (0.8 m thick on the demo grid) metres before its point: with
    'lidar' only a volume whose ground lies a layer too low renders its depth. Validation scores the
    rendered depth against the LiDAR depth either way."""

    free_rays: bool = True
    """Rays that meet no surface inside the grid supervise the volume as empty along them: sky pixels
    (a depth label < 0: the ray meets no surface, as the synthetic benchmark marks them) and LiDAR
    points beyond where the ray leaves the grid. The rendered depth then composites the light that
    leaves the grid at the grid's far side, ``D = sum_i w_i t_i + T_end t_far`` (NeRF's background
    term), and such a ray's target is ``t_far``: its loss ``sum_i w_i (t_far - t_i)`` is zero only for
    an empty ray. In 2D-only training these rays are the only evidence that a voxel is free. False:
    the paper's ``D = sum_i w_i t_i`` on LiDAR points inside the grid only. Validation scores the
    depth this head renders, so with ``free_rays`` a ray's unabsorbed light counts at ``t_far`` there
    too: depth scores of runs with and without it compare two estimators of the same LiDAR depth."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        if self.target not in ("lidar", "voxel_entry"):
            raise ValueError(f"target must be 'lidar' or 'voxel_entry', got {self.target!r}")
        if self.free_rays and not self.inside_grid_only:
            raise ValueError("inside_grid_only=false acts only without free_rays: under free_rays a LiDAR point beyond "
                             "the grid is a free-space ray, never a depth target; set free_rays=false to supervise it at its depth")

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

    def supervised(self, labels: Tensor, kept: Tensor | None) -> Tensor:
        """Every LiDAR point (one beyond the grid is a free-space ray, decided per ray against where it
        leaves the grid), and the sky pixels with ``free_rays``; the beyond-grid rule of the other heads
        does not apply. Without ``free_rays``: the LiDAR points inside the grid (``kept``'s rule for them)."""
        if self.cfg.free_rays:
            return labels != 0
        has = labels > 0
        return has & kept if kept is not None and self.cfg.inside_grid_only else has

    def render(self, fields: RayFields, volume: Tensor | None) -> Tensor:
        s = fields.samples
        depth = composite(s.weights, s.t.unsqueeze(-1)).squeeze(-1)
        if self.cfg.free_rays:
            depth = depth + s.transmittance_end.to(depth.dtype) * s.t_far.to(depth.dtype)
        return torch.stack([depth, s.t_far.to(depth.dtype)], dim=-1)

    def _split(self, rendered: Tensor, target: Tensor, ctx: LossContext | None):
        """(R,) bool surface rays and free-space rays among the supervised ones."""
        t_far = rendered[:, 1]
        surf = target > 0 if ctx is None else ctx.mask(target > 0)
        if self.cfg.inside_grid_only or self.cfg.free_rays:
            surf = surf & (target <= t_far)
        free = torch.zeros_like(surf)
        if self.cfg.free_rays:
            free = (target < 0) | (target > t_far)
            free = free if ctx is None else ctx.mask(free)
        return surf, free

    def loss(self, rendered: Tensor, target: Tensor, ctx: LossContext | None = None) -> Tensor:
        surf, free = self._split(rendered, target, ctx)
        if self.cfg.target == "voxel_entry":
            if ctx is None or ctx.entry_depth is None:
                raise ValueError("model.aux.depth.target=voxel_entry needs the rays' voxel entry depths (the renderer's LossContext)")
            goal = ctx.entry_depth.to(target.dtype)
        else:
            goal = target
        goal = torch.where(free, rendered[:, 1].to(goal.dtype), goal)
        return depth_l1(rendered[:, 0], goal, surf | free, ctx.weight if ctx is not None else None)

    def ray_stats(self, name: str, rendered: Tensor, target: Tensor, ctx: LossContext) -> dict[str, float]:
        """Free-space rays supervised, and the mean rendered and LiDAR depth (m) of the surface rays."""
        surf, free = self._split(rendered, target, ctx)
        out = {f"rays/{name}_free": int(free.sum())}
        if surf.any():
            out[f"{name}/rendered_m"] = float(rendered[surf, 0].mean())
            out[f"{name}/lidar_m"] = float(target[surf].float().mean())
        return out

    def score_metric(self, num_classes: int, free_id: int) -> DepthScores:
        return DepthScores()

    def update_score(self, metric: DepthScores, rendered: Tensor, labels: Tensor) -> None:
        update_depth(metric, rendered, labels, self.cfg.inside_grid_only)

    def score_results(self, metric: DepthScores) -> dict[str, float]:
        return depth_results(metric)
