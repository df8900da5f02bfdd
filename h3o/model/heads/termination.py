"""Ray termination and line of sight: a LiDAR return says where its ray ends *and* that the space before it is
empty. The loss is ``-ln`` of the ray's weight inside its label's surface voxel, split in two parts:

- line of sight, ``-ln T(t_enter) = sum_{t_i < t_enter} tau_i delta_i``: the light reaching the surface voxel
  (the optical depth before it); zero only for a line of sight that is empty;
- termination, ``-ln(1 - exp(-sum_{t_enter <= t_i < t_exit} tau_i delta_i))``: the light stopped inside that
  voxel; zero only for a voxel that stops the ray.

Their sum is ``-ln w_surface``, with ``w_surface`` the rendering weight of the label's voxel. Under
``density_from: occupancy`` (``tau = -ln p_free / voxel_size``) the line-of-sight part is the cross-entropy
"free" of every voxel the ray crosses before its surface, weighted by the length it crosses, and the termination
part a binary cross-entropy "occupied" of the surface voxel: the label is put into the voxels it describes, not
only into an expected depth, which a ray can also render with matter anywhere in front of the surface. A
free-space ray (sky, a return beyond the grid) has only the line-of-sight part, over its whole length in the grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from h3o.data.aux_labels import DEPTH_LABELS, LabelSpec
from h3o.model.heads.base import AuxHead, LossContext, RayFields, pick_window
from h3o.model.raymarch import WINDOWS


@dataclass
class TerminationHeadConfig:
    """Ray-termination and line-of-sight loss on the LiDAR depth labels (``h3o.model.heads.termination``)."""

    enabled: bool = True
    """Add the loss."""
    weight: float = 0.05
    """Loss weight."""
    free_space_weight: float = 1.0
    """Weight of the line-of-sight part against 1 for the termination part."""
    free_rays: bool = True
    """Sky pixels and LiDAR points beyond the grid supervise their whole ray in the grid as free."""
    window: str = "point"
    """The label's surface voxel along its ray: 'point' (the voxel holding its LiDAR return; with ``occupied_wins``
    the voxels of other returns the ray crosses first are neither free nor its surface: the labels placed in the
    voxels their points lie in) or 'entry' (the first voxel of the sample's LiDAR surface the ray enters: where a
    volume holding exactly those voxels stops it)."""
    occupied_wins: bool = True
    """The line of sight skips the samples in voxels that hold a LiDAR point of the sample (its LiDAR surface): a
    ray crossing the corner of another return's voxel on its way does not teach that voxel free (Occ3D's
    ray-casting rule). False: every sample before the ray's own surface voxel is line of sight."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        if self.weight < 0 or self.free_space_weight < 0:
            raise ValueError(f"weight and free_space_weight must be >= 0, got {self.weight}, {self.free_space_weight}")
        if self.window not in WINDOWS:
            raise ValueError(f"window must be one of {WINDOWS}, got {self.window!r}")

    def build(self, feat_channels: int, num_classes: int) -> "TerminationHead":
        return TerminationHead(self)

    def label_spec(self) -> LabelSpec:
        """The spec of the head's labels, without building it (for the data side)."""
        return TerminationHead.labels


def window_masks(t: Tensor, valid: Tensor, window: Tensor, occupied: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """(before, within): (R, M) bool, the valid samples ``t`` (R, M) before each ray's label window (R, 2)
    ``[t_enter, t_exit)`` and inside it (a NaN window has neither; an infinite one every valid sample before);
    samples of ``occupied`` (R, M) bool (in a voxel holding some LiDAR point) are never ``before``: the return
    inside a voxel says it is occupied, a ray that crosses it elsewhere does not make it free (Occ3D's rule)."""
    lo, hi = window[:, :1].to(t.dtype), window[:, 1:].to(t.dtype)
    before = valid & (t < lo)
    if occupied is not None:
        before = before & ~occupied
    return before, valid & (t >= lo) & (t < hi)


def termination_terms(optical: Tensor, before: Tensor, within: Tensor) -> Tensor:
    """(R, 3): per ray the optical depth before its window, inside it, and its number of samples inside it, from
    the samples' (R, M) ``optical`` depths and the (R, M) bool masks of ``window_masks``."""
    od = optical.to(torch.promote_types(optical.dtype, torch.float32))
    return torch.stack([(od * before).sum(1), (od * within).sum(1), within.sum(1).to(od.dtype)], dim=-1)


def termination_loss(terms: Tensor, window: Tensor, keep: Tensor, free_space_weight: float = 1.0,
                     weight: Tensor | None = None, free_rays: bool = True) -> tuple[Tensor, dict[str, int]]:
    """The mean over the supervised rays of ``free_space_weight * (optical depth before) - ln(1 - exp(-optical
    depth inside))`` (the second term only for a ray with a finite window holding samples).

    Args:
        terms: (R, 3) ``termination_terms``; window: (R, 2) ``label_windows``; keep: (R,) bool rays this head
            supervises; weight: (R,) per-ray weights of the mean, or None.
    Returns:
        the loss, and the counts {'surface': rays with a surface window and samples in it, 'free': free-space
        rays, 'no_samples': surface rays whose window no sample falls in (step longer than the crossing; only their
        line of sight is supervised)}.
    """
    finite = torch.isfinite(window[:, 0])
    free = torch.isinf(window[:, 0]) & keep & free_rays
    has = finite & keep & (terms[:, 2] > 0)
    thin = finite & keep & (terms[:, 2] == 0)
    rays = has | free | thin
    stop = -torch.log(-torch.expm1(-terms[:, 1].clamp_min(1e-12)))  # finite where a voxel reads exactly free
    per_ray = free_space_weight * terms[:, 0] + torch.where(has, stop, torch.zeros_like(stop))
    counts = {"surface": int(has.sum()), "free": int(free.sum()), "no_samples": int(thin.sum())}
    if not rays.any():
        return terms.sum() * 0.0, counts
    w = rays.to(per_ray.dtype) if weight is None else rays.to(per_ray.dtype) * weight.to(per_ray.dtype)
    per_ray = torch.where(rays, per_ray, torch.zeros_like(per_ray))
    return (w * per_ray).sum() / w.sum().clamp_min(1e-12), counts


class TerminationHead(AuxHead):
    labels = DEPTH_LABELS
    wants_label_window = True

    def __init__(self, cfg: TerminationHeadConfig):
        super().__init__(cfg.weight)
        self.cfg = cfg

    def supervised(self, labels: Tensor, kept: Tensor | None) -> Tensor:
        """Every pixel with a LiDAR point or marked sky (``free_rays``); a point beyond the grid is a free ray."""
        return labels != 0 if self.cfg.free_rays else labels > 0

    def render(self, fields: RayFields, volume: Tensor | None) -> Tensor:
        """(R, 3) ``termination_terms`` of the chunk's rays (their windows from ``fields.window``); zeros for rays
        without label windows (``render_maps``: the term has no map to draw or score)."""
        s = fields.samples
        if fields.window is None or s.optical is None:
            return s.t.new_zeros(s.t.shape[0], 3)
        window = pick_window(fields.window, self.cfg.window)
        before, within = window_masks(s.t, s.valid, window, fields.on_surface if self.cfg.occupied_wins else None)
        return termination_terms(s.optical, before, within)

    def _loss(self, rendered: Tensor, ctx: LossContext | None):
        if ctx is None or ctx.window is None:
            raise ValueError("model.aux.termination needs the rays' label windows (the renderer's LossContext)")
        keep = torch.ones(rendered.shape[0], dtype=torch.bool, device=rendered.device) if ctx.keep is None else ctx.keep
        return termination_loss(rendered, pick_window(ctx.window, self.cfg.window), keep, self.cfg.free_space_weight, ctx.weight,
                                self.cfg.free_rays)

    def loss(self, rendered: Tensor, target: Tensor, ctx: LossContext | None = None) -> Tensor:
        return self._loss(rendered, ctx)[0]

    def ray_stats(self, name: str, rendered: Tensor, target: Tensor, ctx: LossContext) -> dict[str, float]:
        """Rays by kind (surface, free space, surface without a sample in its voxel) and the samples each part reads."""
        _, counts = self._loss(rendered, ctx)
        out = {f"rays/{name}_{k}": v for k, v in counts.items()}
        out[f"{name}/window_samples"] = int(rendered[:, 2].sum())
        return out
