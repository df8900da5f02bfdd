"""The occupancy metric suite: every 3D score of one evaluation, built and read in one place for the
validation of a model (``h3o.lit.module``) and for saved predictions (``h3o.metrics.saved``).

``OccupancySuite`` holds Occ3D mIoU, and for a full evaluation the reconstruction F-score, RayIoU,
SemanticKITTI's SSC scores and the height baseline; ``results`` turns their summed (DDP-safe) states
into the results dict (percent) of ``h3o.metrics.report.results_from_metrics``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from h3o.metrics.baseline import expand_baseline
from h3o.metrics.fscore import ReconstructionFScore
from h3o.metrics.occ3d import Occ3DMIoU
from h3o.metrics.rayiou import RayIoU, lidar_origin
from h3o.metrics.report import results_from_metrics, ssc_results
from h3o.metrics.ssc import SSCMetric


class OccupancySuite(nn.Module):
    """The 3D scores of one evaluation, updated batch by batch.

    Args:
        num_classes, free_id: the label set (``free_id`` 0 = SemanticKITTI-style "empty").
        voxel_size, range_min: the grid, for the F-score's and RayIoU's metric distances.
        full: besides mIoU, the reconstruction F-score (and the optional scores below).
        rayiou: RayIoU (only with ``full``); ``ray_origin`` (3,) metres fixes one origin for every
            sample (None: the metric's default, or per-sample origins given to ``update``).
        ssc: SemanticKITTI's SSC metrics, scored over ``~mask`` as its invalid voxels (only with ``full``).
        baseline_layers: (Z,) class per height of the height baseline, scored on the same GT (only with ``full``).
    """

    def __init__(self, num_classes: int, free_id: int, voxel_size: float, range_min: Sequence[float], *,
                 full: bool = True, rayiou: bool = True, ray_origin=None, ssc: bool = False,
                 baseline_layers: Tensor | None = None) -> None:
        super().__init__()
        self.miou = Occ3DMIoU(num_classes=num_classes, free_id=free_id)
        self.fscore = ReconstructionFScore(voxel_size, range_min, free_id=free_id) if full else None
        ray_kw = {} if ray_origin is None else {"origin": ray_origin}
        self.rayiou = RayIoU(num_classes, free_id, voxel_size, range_min, **ray_kw) if full and rayiou else None
        self.ssc = SSCMetric(num_classes=num_classes, empty_id=0) if full and ssc else None
        self.baseline = Occ3DMIoU(num_classes=num_classes, free_id=free_id) if full and baseline_layers is not None else None
        self.baseline_layers = None if self.baseline is None else torch.as_tensor(baseline_layers).long()
        self.free_id = free_id

    def update(self, pred: Tensor, gt: Tensor, mask: Tensor | None, ray_origins=None) -> None:
        """pred, gt (B, X, Y, Z) int64 class ids; mask (B, X, Y, Z) bool (``mask_camera``) or None;
        ``ray_origins``: (T, 3) metres, RayIoU's origins for this sample (B = 1), or None."""
        self.miou.update(pred, gt, mask)
        if self.fscore is not None:
            self.fscore.update(pred, gt, mask)
        if self.ssc is not None:  # mask_camera = not .invalid for SemanticKITTI
            self.ssc.update(pred, gt, None if mask is None else ~mask)
        if self.rayiou is not None:
            self.rayiou.update(pred, gt, ray_origins)
        if self.baseline is not None:
            base = expand_baseline(self.baseline_layers, gt.shape[1:]).to(gt.device)
            self.baseline.update(base.expand_as(gt), gt, mask)

    def results(self, class_names: Sequence[str], num_samples: int | None = None) -> dict:
        """The results dict (percent, ``results_from_metrics``'s keys, plus ``ssc`` when scored).
        ``num_samples`` defaults to the F-score's count of scored samples (summed over ranks)."""
        if num_samples is None:
            num_samples = int(self.fscore.compute()["num_samples"]) if self.fscore is not None else 0
        out = results_from_metrics(self.miou, self.fscore, self.rayiou, self.baseline, list(class_names), self.free_id,
                                   self.baseline_layers, num_samples)
        if self.ssc is not None:
            out["ssc"] = ssc_results(self.ssc)
        return out

    def reset(self) -> None:
        for metric in (self.miou, self.fscore, self.rayiou, self.ssc, self.baseline):
            if metric is not None:
                metric.reset()


def evaluation_suite(class_names: Sequence[str], free_id: int, voxel_size: float, range_min: Sequence[float], *,
                     rayiou: bool = True, baseline_layers: Tensor | None = None) -> OccupancySuite:
    """The full suite of an evaluation of the benchmark that ``class_names`` and ``free_id`` name, as validation
    builds it (``h3o.lit.module.H3OModule.enable_full_eval``): RayIoU cast from that benchmark's LiDAR
    (``h3o.metrics.rayiou.lidar_origin``), and SemanticKITTI's SSC scores for SemanticKITTI-style labels
    (free id 0, "empty")."""
    return OccupancySuite(len(class_names), free_id, voxel_size, range_min, full=True, rayiou=rayiou,
                          ray_origin=lidar_origin(class_names), ssc=free_id == 0, baseline_layers=baseline_layers)
