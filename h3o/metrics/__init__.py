"""Benchmark metrics as torchmetrics Metrics with summed (DDP-safe) state.

- ``Occ3DMIoU``: Occ3D-nuScenes mIoU (confusion matrix over mask_camera, free included);
- ``SSCMetric``: SemanticKITTI SSC mIoU and completion IoU / precision / recall;
- ``ReconstructionFScore``: Occ3D reconstruction precision / recall / F-score;
- ``DepthScores`` / ``SemanticScores2D`` / ``NormalScores``: rendered 2D maps against their labels;
- ``RayIoU``: SparseOcc's ray-based IoU in plain torch;
- ``height_baseline`` / ``expand_baseline``: the trivial one-class-per-height baseline.
"""

from h3o.metrics.baseline import baseline_miou, expand_baseline, height_baseline, layer_histograms
from h3o.metrics.fscore import ReconstructionFScore
from h3o.metrics.occ3d import Occ3DMIoU, confusion_matrix, iou_from_confusion
from h3o.metrics.rayiou import DEFAULT_LIDAR_ORIGIN, RayIoU, cast_rays, lidar_origin, lidar_ray_directions
from h3o.metrics.reconstruction import DepthScores, NormalScores, SemanticScores2D
from h3o.metrics.ssc import SSCMetric

__all__ = [
    "DEFAULT_LIDAR_ORIGIN",
    "DepthScores",
    "NormalScores",
    "Occ3DMIoU",
    "RayIoU",
    "ReconstructionFScore",
    "SSCMetric",
    "SemanticScores2D",
    "baseline_miou",
    "cast_rays",
    "confusion_matrix",
    "expand_baseline",
    "height_baseline",
    "iou_from_confusion",
    "layer_histograms",
    "lidar_origin",
    "lidar_ray_directions",
]
