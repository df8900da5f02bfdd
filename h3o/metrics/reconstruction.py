"""Scores of the rendered 2D maps against their labels (depth, 2D semantics, normals; any head may declare its own).

Every score is accumulated per labelled pixel over the whole split (not averaged per image or per
sample), as sums in the metric state, so that two processes' states summed equal one process over all
the data (DDP-safe: ``dist_reduce_fx="sum"``). The pixels that count are each head's labelled ones:

- depth (``DepthScores``): pixels with a label ``d* > 0`` (callers restrict them to labels inside the
  grid, as the depth loss does with ``DepthHeadConfig.inside_grid_only``); with ``n`` such pixels,
  ``abs_rel = sum |d - d*| / d* / n``, ``rmse = sqrt(sum (d - d*)^2 / n)`` (metres) and
  ``delta1 = #{max(d / d*, d* / d) < 1.25} / n`` (a rendered depth ``d <= 0`` never counts as within);
- 2D semantics (``SemanticScores2D``): pixels with a label ``!= 255``; one confusion matrix over all
  classes, free included, from the argmax of the rendered class scores; IoU per class = TP / (TP + FP
  + FN), mIoU = mean over the non-free classes present in the label or the prediction (a class absent
  from both is left out, as Occ3D). LiDAR-projected labels never carry free (a LiDAR return hits a
  surface) and sky pixels have no label, so a pixel predicted free counts as a false negative of its
  labelled class and free itself is not averaged;
- normals (``NormalScores``): pixels whose label is a non-zero vector; both vectors are normalised,
  ``mean_angle_deg = sum angle / n`` with ``angle = acos(<n, n*>)`` in degrees and ``within_30deg =
  #{angle < 30} / n``.

``compute()`` returns plain floats (NaN when no pixel counted); ratios are fractions in [0, 1].
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torchmetrics import Metric

from h3o.data.classes import IGNORE_INDEX
from h3o.metrics.occ3d import ConfusionMIoU, confusion_matrix


def _flat_valid(valid: Tensor | None, n: int, device) -> Tensor:
    if valid is None:
        return torch.ones(n, dtype=torch.bool, device=device)
    return valid.reshape(-1).bool()


class DepthScores(Metric):
    """Depth AbsRel, RMSE and delta < 1.25 over labelled pixels.

    States (float64 sums): ``abs_rel_sum`` = sum |d - d*| / d*, ``sq_sum`` = sum (d - d*)^2,
    ``delta1_count`` = #{max(d/d*, d*/d) < 1.25}, ``count`` = #pixels.
    """

    full_state_update = False
    is_differentiable = False

    def __init__(self, delta: float = 1.25, **kwargs) -> None:
        super().__init__(**kwargs)
        self.delta = float(delta)
        for name in ("abs_rel_sum", "sq_sum", "delta1_count", "count"):
            self.add_state(name, torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: Tensor, target: Tensor, valid: Tensor | None = None) -> None:
        """pred, target: (...) metres (same shape); valid: (...) bool or None. Only pixels with
        ``valid & (target > 0)`` count."""
        if pred.shape != target.shape:
            raise ValueError(f"DepthScores: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
        p, t = pred.reshape(-1).double(), target.reshape(-1).double()
        keep = _flat_valid(valid, t.numel(), t.device) & (t > 0)
        p, t = p[keep], t[keep]
        err = p - t
        ratio = torch.where(p > 0, torch.maximum(p / t, t / p.clamp(min=1e-12)), torch.full_like(p, math.inf))
        self.abs_rel_sum += (err.abs() / t).sum().to(self.abs_rel_sum.device)
        self.sq_sum += err.square().sum().to(self.sq_sum.device)
        self.delta1_count += (ratio < self.delta).sum().to(self.delta1_count)
        self.count += float(t.numel())

    def compute(self) -> dict[str, float]:
        n = float(self.count)
        if n == 0:
            return {"abs_rel": math.nan, "rmse": math.nan, "delta1": math.nan, "count": 0}
        return {
            "abs_rel": float(self.abs_rel_sum) / n,
            "rmse": math.sqrt(float(self.sq_sum) / n),
            "delta1": float(self.delta1_count) / n,
            "count": int(n),
        }


class SemanticScores2D(ConfusionMIoU):
    """2D semantic mIoU over labelled pixels (confusion matrix over all classes, summed over the split).

    ``compute()``: ``miou`` (fraction, mean over the non-free classes present in label or prediction),
    ``per_class_iou`` (num_classes - 1,) NaN for an absent class, ``confusion`` (rows = label).
    """

    def update(self, pred: Tensor, target: Tensor) -> None:
        """pred: (..., K) class scores (logits or probabilities) or (...) integer labels;
        target: (...) integer labels, 255 = no label."""
        if pred.is_floating_point():
            if pred.shape[-1] != self.num_classes or pred.shape[:-1] != target.shape:
                raise ValueError(f"SemanticScores2D: scores {tuple(pred.shape)} do not match labels {tuple(target.shape)} x {self.num_classes} classes")
            pred = pred.argmax(-1)
        elif pred.shape != target.shape:
            raise ValueError(f"SemanticScores2D: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
        valid = target != IGNORE_INDEX
        self.confusion += confusion_matrix(pred, target, self.num_classes, valid).to(self.confusion.device)

    def compute(self) -> dict:
        per_class = self.per_class_iou()
        return {"miou": float(per_class.nanmean()), "per_class_iou": per_class, "confusion": self.confusion.clone()}


class NormalScores(Metric):
    """Normals' mean angular error (degrees) and share within 30 degrees over labelled pixels.

    States (float64): ``angle_sum`` (degrees), ``within_count``, ``count``.
    """

    full_state_update = False
    is_differentiable = False

    def __init__(self, threshold_deg: float = 30.0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.threshold_deg = float(threshold_deg)
        for name in ("angle_sum", "within_count", "count"):
            self.add_state(name, torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: Tensor, target: Tensor) -> None:
        """pred, target: (..., 3) normals in the same frame; a zero target vector = no label."""
        if pred.shape != target.shape or pred.shape[-1] != 3:
            raise ValueError(f"NormalScores: pred {tuple(pred.shape)} and target {tuple(target.shape)} must both be (..., 3)")
        p, t = pred.reshape(-1, 3).double(), target.reshape(-1, 3).double()
        keep = (t != 0).any(-1)
        p, t = p[keep], t[keep]
        cos = (torch.nn.functional.normalize(p, dim=-1) * torch.nn.functional.normalize(t, dim=-1)).sum(-1)
        angle = torch.rad2deg(torch.acos(cos.clamp(-1.0, 1.0)))
        self.angle_sum += angle.sum().to(self.angle_sum.device)
        self.within_count += (angle < self.threshold_deg).sum().to(self.within_count)
        self.count += float(t.shape[0])

    def compute(self) -> dict[str, float]:
        n = float(self.count)
        if n == 0:
            return {"mean_angle_deg": math.nan, "within_30deg": math.nan, "count": 0}
        return {"mean_angle_deg": float(self.angle_sum) / n, "within_30deg": float(self.within_count) / n, "count": int(n)}


# The scores of the three heads of the paper, called by their heads (``h3o.model.heads``): each
# AuxHead declares its own score (``score_metric``, ``update_score``, ``score_results``).


def update_depth(metric: DepthScores, rendered: Tensor, target: Tensor, inside_grid_only: bool = True) -> None:
    """rendered (..., 2): rendered depth and the camera-z where the ray leaves the grid; target (...)
    depth labels. ``inside_grid_only``: count only labels no farther than where their ray leaves the
    grid (the pixels the depth loss supervises with ``DepthHeadConfig.inside_grid_only``)."""
    d, t_far = rendered[..., 0], rendered[..., 1]
    metric.update(d, target, (target <= t_far) if inside_grid_only else None)


def depth_results(metric: DepthScores) -> dict[str, float]:
    """AbsRel (fraction), RMSE (m), delta1 (percent)."""
    d = metric.compute()
    return {"depth_abs_rel": d["abs_rel"], "depth_rmse": d["rmse"], "depth_delta1": d["delta1"] * 100.0}


def semantics_results(metric: SemanticScores2D, prefix: str = "semantics") -> dict[str, float]:
    """2D mIoU (percent), as ``{prefix}_miou``."""
    return {f"{prefix}_miou": metric.compute()["miou"] * 100.0}


def update_normals(metric: NormalScores, rendered: Tensor, target: Tensor) -> None:
    """rendered (B, N, h, w, 3); target (B, N, 3, h, w) normal labels."""
    metric.update(rendered, target.permute(0, 1, 3, 4, 2))


def normals_results(metric: NormalScores) -> dict[str, float]:
    """Mean angle (degrees) and the share within 30 degrees (percent)."""
    n = metric.compute()
    return {"normals_mean_angle_deg": n["mean_angle_deg"], "normals_within_30deg": n["within_30deg"] * 100.0}


def build_reconstruction_metrics(heads, num_classes: int, free_id: int) -> torch.nn.ModuleDict:
    """One metric per head of ``heads`` ({name: AuxHead}) that declares a score (``score_metric``)."""
    out = torch.nn.ModuleDict()
    for name, head in heads.items():
        metric = head.score_metric(num_classes, free_id)
        if metric is not None:
            out[name] = metric
    return out


def reconstruction_results(metrics, heads) -> dict[str, float]:
    """The ``reconstruction`` block from updated metrics, each head's ``score_results`` in turn: AbsRel
    (fraction), RMSE (m), delta1, mIoU and within-30 (percent, like every other share in
    results.json) and the mean angle (degrees) for the heads of the paper."""
    out: dict[str, float] = {}
    for name, metric in metrics.items():
        out.update(heads[name].score_results(metric))
    return out


def update_from_maps(metrics, maps: dict[str, Tensor], batch: dict, heads, keep: Tensor | None = None) -> None:
    """Update ``metrics`` with rendered full maps and the batch's 2D labels.

    Args:
        maps: ``VolumeRenderer.render_maps`` output {head name: (B, N, h, w, D)} (depth D = 2:
            rendered depth and camera-z where the ray leaves the grid; semantics D = K class scores;
            normals D = 3, camera frame).
        batch: each head's labels under its ``label_key``: (B, N, [D,] h, w).
        heads: {name: AuxHead}; a head whose map or label is absent is skipped.
        keep: (B, N, h, w) bool or None: the pixels whose labels count (``VolumeRenderer.kept_pixels``,
            the mask training uses); the others are scored as unlabelled.
    """
    for name, metric in metrics.items():
        head = heads[name]
        if name in maps and head.label_key in batch:
            labels = batch[head.label_key]
            if keep is not None:
                labels = head.labels.drop(labels, keep)
            head.update_score(metric, maps[name], labels)
