"""Direct point supervision along the label rays: points of each LiDAR ray before its return are free, the
points in its surface voxel carry its class, and both supervise the occupancy logits there with a
cross-entropy, without going through compositing (as QueryOcc supervises query points along LiDAR rays).

The points are the ray's own samples (``model.renderer.step_ratio``, nearest or trilinear reads as the renderer's
``interpolation``): up to ``free_points`` of those before the label's surface voxel (``label_windows``), drawn at
random each step, and every sample inside that voxel. A free-space ray (sky, a return beyond the grid) gives free
points along its whole length in the grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from h3o.data.aux_labels import SEMANTIC_LABELS, LabelSpec
from h3o.data.classes import IGNORE_INDEX
from h3o.model.heads.base import AuxHead, LossContext, RayFields, pick_window
from h3o.model.heads.semantics import SEMANTIC_TARGETS
from h3o.model.heads.termination import window_masks
from h3o.model.raymarch import WINDOWS


@dataclass
class RayPointHeadConfig:
    """Cross-entropy on the occupancy logits at points along the LiDAR label rays (``h3o.model.heads.points``)."""

    enabled: bool = True
    """Add the loss."""
    weight: float = 0.05
    """Loss weight."""
    free_points: int = 16
    """Points drawn per ray among its samples before the surface (free); 0 = none."""
    free_weight: float = 1.0
    """Weight of the free points' term against 1 for the surface points' term."""
    window: str = "point"
    """The surface points: in the voxel holding the ray's LiDAR return ('point'; the free points skip other returns'
    voxels under ``occupied_wins``: the labels placed in the voxels their points lie in) or in the first voxel of the
    sample's LiDAR surface the ray enters ('entry')."""
    target: str = "pixel"
    """The class of the surface points: 'pixel' (the ray's LiDAR label: over the rays ending in a voxel the loss's
    optimum is the frequency of their classes, whose largest is the voxel's majority class) or 'voxel_entry' (the
    majority class of the LiDAR labels in the ray's entry voxel, as ``model.aux.semantics.target``; with ``window:
    entry`` only)."""
    occupied_wins: bool = True
    """No free point in a voxel that holds a LiDAR point of the sample (its LiDAR surface): a ray crossing the corner
    of another return's voxel does not teach it free (Occ3D's ray-casting rule). False: any sample before the ray's
    own surface voxel may be a free point."""
    class_weighted: bool = False
    """Weight the surface points' cross-entropy with the 3D loss's class weights (``model.class_weights``)."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        if self.weight < 0 or self.free_weight < 0 or self.free_points < 0:
            raise ValueError(f"weight, free_weight and free_points must be >= 0, got {self.weight}, {self.free_weight}, {self.free_points}")
        if self.target not in SEMANTIC_TARGETS:
            raise ValueError(f"target must be one of {SEMANTIC_TARGETS}, got {self.target!r}")
        if self.window not in WINDOWS:
            raise ValueError(f"window must be one of {WINDOWS}, got {self.window!r}")
        if self.target == "voxel_entry" and self.window != "entry":
            raise ValueError("target=voxel_entry names the entry voxel's class: it needs window=entry")

    def build(self, feat_channels: int, num_classes: int) -> "RayPointHead":
        return RayPointHead(self, num_classes)

    def label_spec(self) -> LabelSpec:
        """The spec of the head's labels, without building it (for the data side)."""
        return RayPointHead.labels


def draw_free_points(before: Tensor, k: int, random: bool) -> Tensor:
    """(R, M) bool: up to ``k`` of each ray's ``before`` (R, M) samples, at random (``random``) or evenly spaced."""
    if k <= 0:
        return torch.zeros_like(before)
    if random:
        score = torch.rand(before.shape, device=before.device)
    else:  # evenly spread: the samples' rank scaled so that every n/k-th comes first
        rank = torch.cumsum(before, 1) - 1
        n = before.sum(1, keepdim=True).clamp_min(1)
        score = 1.0 - torch.frac(rank * k / n.to(torch.float32))
    score = torch.where(before, score, torch.full_like(score, -1.0))
    top = score.topk(min(k, before.shape[1]), dim=1).indices
    out = torch.zeros_like(before)
    out.scatter_(1, top, True)
    return out & before


def point_log_probs(log_p: Tensor, r: Tensor, rows: int) -> tuple[Tensor, Tensor]:
    """(rows, K) the mean over each ray's points of ``log_p`` (Q, K) (points of ray ``r`` (Q,)), and (rows,) their count."""
    total = log_p.new_zeros(rows, log_p.shape[1]).index_add(0, r, log_p)
    count = torch.bincount(r, minlength=rows).to(log_p.dtype)
    return total / count.clamp_min(1)[:, None], count


class RayPointHead(AuxHead):
    labels = SEMANTIC_LABELS
    input = "occupancy_logits"
    wants_label_window = True

    def __init__(self, cfg: RayPointHeadConfig, num_classes: int):
        super().__init__(cfg.weight)
        self.cfg = cfg
        self.num_classes = num_classes
        self.wants_entry_class = cfg.target == "voxel_entry"

    def prepare(self, feats: Tensor) -> Tensor:
        """The occupancy logits (B, K, X, Y, Z), as they are."""
        return feats

    def supervised(self, labels: Tensor, kept: Tensor | None) -> Tensor:
        """The pixels with a LiDAR class (rays drawn for this head); the beyond-grid rule does not apply: a return
        beyond the grid makes a free-space ray (its window). The free points of every other ray drawn (a depth
        head's sky rays among them) are read too."""
        return self.labelled(labels)

    def render(self, fields: RayFields, volume: Tensor | None) -> Tensor:
        """(R, 2K + 2): the mean log-softmax of the logits over each ray's free points, their count, the mean over
        its surface points, their count; zeros for rays without label windows (``render_maps``: the term has no map)."""
        s = fields.samples
        if fields.window is None or volume is None:
            return s.t.new_zeros(s.t.shape[0], 2 * self.num_classes + 2)
        window = pick_window(fields.window, self.cfg.window)
        before, within = window_masks(s.t, s.valid, window, fields.on_surface if self.cfg.occupied_wins else None)
        free = draw_free_points(before, self.cfg.free_points, self.training)
        R = s.t.shape[0]
        parts = []
        for mask in (free, within):
            r, i = mask.nonzero(as_tuple=True)
            log_p = torch.log_softmax(fields.sample_at(volume, r, i).float(), dim=-1)
            mean, count = point_log_probs(log_p, r, R)
            parts += [mean, count[:, None]]
        return torch.cat(parts, dim=-1)

    def loss_terms(self, rendered: Tensor, target: Tensor, ctx: LossContext | None):
        """(free term, surface term, counts) of the batch's rays; each term a weighted mean over its rays."""
        if ctx is None or ctx.free_id is None:
            raise ValueError("model.aux.ray_points needs the renderer's LossContext with the free class id")
        K = self.num_classes
        free_lp, n_free, surf_lp, n_surf = rendered[:, :K], rendered[:, K], rendered[:, K + 1:2 * K + 1], rendered[:, 2 * K + 1]
        w = torch.ones_like(n_free) if ctx.weight is None else ctx.weight.to(n_free.dtype)
        has_free = n_free > 0
        cls = target.long()
        valid_cls = (cls != IGNORE_INDEX) & (cls >= 0) & (cls < K) & (cls != ctx.free_id) & (n_surf > 0)
        free_term = ((w * -free_lp[:, ctx.free_id]) * has_free).sum() / (w * has_free).sum().clamp_min(1e-12)
        picked = surf_lp.gather(1, cls.clamp(0, K - 1)[:, None])[:, 0]
        cw = w
        if self.cfg.class_weighted and ctx.class_weights is not None:
            cw = w * ctx.class_weights.to(w)[cls.clamp(0, K - 1)]
        surf_term = ((cw * -picked) * valid_cls).sum() / (cw * valid_cls).sum().clamp_min(1e-12)
        counts = {"free_rays": int(has_free.sum()), "free_points": int(n_free.sum()), "surface_rays": int(valid_cls.sum()),
                  "surface_points": int(n_surf[valid_cls].sum())}
        return free_term, surf_term, counts

    def loss(self, rendered: Tensor, target: Tensor, ctx: LossContext | None = None) -> Tensor:
        free_term, surf_term, _ = self.loss_terms(rendered, target, ctx)
        return self.cfg.free_weight * free_term + surf_term

    def ray_stats(self, name: str, rendered: Tensor, target: Tensor, ctx: LossContext) -> dict[str, float]:
        """The rays and points each term read (free points before the surface, surface points with a class)."""
        return {f"rays/{name}_{k}": v for k, v in self.loss_terms(rendered, target, ctx)[2].items()}
