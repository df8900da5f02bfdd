"""RayIoU (SparseOcc, Liu et al. 2024) in plain torch.

Definition (SparseOcc's ``ray_metrics.py``): LiDAR-like rays are cast from one or more origins through
the GT and through the predicted occupancy (occupied = any class but free). Along each ray the voxels
are traversed exactly (Amanatides-Woo), the first occupied voxel is the hit, its class the ray's class
and the distance from the origin to where the ray *leaves* that voxel the ray's depth; a ray that
leaves the grid without a hit has class free. Only rays whose GT class is not free are evaluated. Per
class c, summed over all rays of all origins and samples: ``gt[c]`` = rays with GT class c, ``pred[c]``
= rays with predicted class c, ``tp[c, k]`` = rays with both classes c and |depth error| < threshold_k
(1, 2, 4 m). IoU[c, k] = tp / (gt + pred - tp); RayIoU@k = nan-mean over the non-free classes and
RayIoU = nan-mean over all (class, threshold) pairs (= the mean of the three, since absence does not
depend on k). No camera mask is applied: RayIoU scores the full grid, as in SparseOcc.

Rays: SparseOcc's pattern: pitch angles -(pi/2 - atan(k)) for k = 1..10, continued with the last
spacing up to 0.21 rad (39 pitches), times 360 azimuths (1 degree) = 14,040 rays per origin;
``num_azimuths`` makes it coarser or finer. Ray origins and end points are rounded to float32 in voxel
units before the traversal in float64, as the reference does.

Origins: SparseOcc casts from up to 8 origins per sample, the LiDAR positions of the scene's keyframes
(those within 39 m) expressed in the current ego frame; ``h3o.data.nuscenes.poses.KeyframeOrigins``
builds them from the nuScenes tables, and ``update(..., origins=...)`` takes them. Without origins a
sample is cast from one origin, the current keyframe's LiDAR position (``DEFAULT_LIDAR_ORIGIN``, the
value in SparseOcc's code): the *one-origin variant*, close to but not equal to the official RayIoU.
The metric counts the samples scored each way (``origins_used()`` says which), so reports can name the
variant. Origins must lie inside the grid. SemanticKITTI's grid is in the velodyne frame, so its
sensor sits at the frame origin: ``SEMANTICKITTI_LIDAR_ORIGIN`` = (0, 0, 0) (``lidar_origin`` picks
the value for a class set).
The traversal is the exact voxel walk (not fixed-step marching), vectorised over rays.

Unknown GT voxels (255, ``IGNORE_INDEX``: SemanticKITTI's ``.invalid`` voxels and the raw ids its
``evaluate_completion.py`` ignores): a 255 voxel is *unknown*, neither free nor a class. A GT ray stops
at the first voxel that is not free, 255 included; a ray that stops at a 255 voxel has no known class
or depth and is not evaluated (it counts in neither ``gt``, ``pred`` nor ``tp``), like a ray whose GT
is free. So every evaluated ray passes only through known free voxels before its GT hit, and the
prediction is never scored on unknown space. (Treating 255 as free instead would let rays pass through
unlabelled structure and score the prediction against whatever lies behind it.) Predictions must be in
[0, num_classes).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torchmetrics import Metric

from h3o.core.voxel_walk import first_hit
from h3o.data.classes import IGNORE_INDEX, SEMANTICKITTI_CLASSES
from h3o.metrics.iou import iou_from_counts
from h3o.metrics.occ3d import check_label_grids

DEFAULT_LIDAR_ORIGIN = (0.9858, 0.0, 1.8402)
"""nuScenes LIDAR_TOP position in the ego frame (metres), SparseOcc's single-origin value."""
SEMANTICKITTI_LIDAR_ORIGIN = (0.0, 0.0, 0.0)
"""SemanticKITTI's velodyne in its grid's frame (the velodyne frame of the frame itself), metres."""


def lidar_origin(class_names) -> tuple[float, float, float]:
    """The single RayIoU origin (metres, grid frame) of a benchmark named by its class list:
    ``SEMANTICKITTI_LIDAR_ORIGIN`` for SemanticKITTI's classes, else nuScenes' ``DEFAULT_LIDAR_ORIGIN``."""
    return SEMANTICKITTI_LIDAR_ORIGIN if list(class_names) == SEMANTICKITTI_CLASSES else DEFAULT_LIDAR_ORIGIN


def lidar_pitch_angles() -> list[float]:
    """SparseOcc's 39 ray elevations (radians), from -pi/4 up to just above 0.21 rad."""
    pitches = [-(math.pi / 2 - math.atan(k + 1)) for k in range(10)]
    while pitches[-1] < 0.21:
        pitches.append(pitches[-1] + (pitches[-1] - pitches[-2]))
    return pitches


def lidar_ray_directions(num_azimuths: int = 360) -> Tensor:
    """(len(pitches) * num_azimuths, 3) float32 unit directions, pitch-major, azimuth from 0 (+x) ccw."""
    pitch = torch.tensor(lidar_pitch_angles(), dtype=torch.float64)[:, None]
    az = torch.deg2rad(torch.arange(num_azimuths, dtype=torch.float64) * (360.0 / num_azimuths))[None]
    dirs = torch.stack(
        [torch.cos(pitch) * torch.cos(az), torch.cos(pitch) * torch.sin(az), torch.sin(pitch).expand(-1, az.shape[1])],
        dim=-1,
    )
    return dirs.reshape(-1, 3).float()


def rays_in_voxel_units(origins: Tensor, directions: Tensor, range_min, voxel_size: float):
    """All (origin, direction) pairs as rays in voxel units.

    Args:
        origins: (T, 3) ray origins in metres (ego frame).
        directions: (R, 3) unit directions.
    Returns:
        o: (T*R, 3) float64 origins in voxel units (``(p - range_min) / voxel_size``, rounded to
        float32 as SparseOcc does); d: (T*R, 3) float64 unit directions. Origin-major order.
    """
    rmin = torch.as_tensor(range_min, dtype=torch.float64)
    org = origins.double()[:, None, :]  # (T, 1, 3)
    o = ((org - rmin) / voxel_size).float().double().expand(-1, directions.shape[0], -1)
    e = ((directions.double()[None] + org - rmin) / voxel_size).float().double()
    r = e - o
    d = r / r.norm(dim=-1, keepdim=True)
    return o.reshape(-1, 3), d.reshape(-1, 3)


def cast_rays(occupied: Tensor, origins: Tensor, directions: Tensor):
    """First occupied voxel along each ray, by exact voxel traversal (``h3o.core.voxel_walk.first_hit``).

    Args:
        occupied: (X, Y, Z) bool grid.
        origins: (N, 3) ray origins in voxel units (voxel [i, j, k] spans [i, i+1) x ...), inside the grid.
        directions: (N, 3) unit directions (voxel units).
    Returns:
        depth: (N,) float64, distance (voxel units) from the origin to where the ray leaves the hit
        voxel, or the last voxel inside the grid when there is no hit;
        index: (N, 3) int64 that voxel; hit: (N,) bool.
    """
    try:
        _, depth, index, hit = first_hit(occupied, origins, directions)
    except ValueError as e:
        raise ValueError(str(e).replace("first_hit", "cast_rays")) from None
    return depth, index, hit


def ray_classes_and_depths(labels: Tensor, origins_vox: Tensor, dirs: Tensor, free_id: int, voxel_size: float):
    """(N,) int64 class of each ray's first hit (free_id when none) and (N,) float64 depth in metres."""
    depth, index, hit = cast_rays(labels != free_id, origins_vox, dirs)
    cls = labels[index[:, 0], index[:, 1], index[:, 2]].long()
    cls = torch.where(hit, cls, torch.full_like(cls, free_id))
    return cls, depth * voxel_size


class RayIoU(Metric):
    """SparseOcc's RayIoU; see the module docstring for the definition and the single-origin default.

    ``compute()`` returns a dict (float64, fractions in [0, 1]): ``rayiou`` (scalar), ``rayiou_at``
    (len(thresholds),) the per-threshold class means, ``per_class`` (len(thresholds), num_classes - 1)
    IoU per threshold and non-free class (NaN for a class with no GT and no predicted ray), and the
    int64 counts ``gt_count``, ``pred_count`` (num_classes,), ``tp_count`` (len(thresholds), num_classes).
    """

    full_state_update = False
    higher_is_better = True
    is_differentiable = False

    def __init__(
        self,
        num_classes: int = 18,
        free_id: int = 17,
        voxel_size: float = 0.4,
        range_min=(-40.0, -40.0, -1.0),
        thresholds=(1.0, 2.0, 4.0),
        origin=DEFAULT_LIDAR_ORIGIN,
        num_azimuths: int = 360,
        ray_directions: Tensor | None = None,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        self.num_classes = num_classes
        self.free_id = free_id
        self.voxel_size = float(voxel_size)
        self.range_min = tuple(float(v) for v in range_min)
        self.thresholds = tuple(float(t) for t in thresholds)
        self.default_origins = torch.tensor([origin], dtype=torch.float64)
        self.directions = lidar_ray_directions(num_azimuths) if ray_directions is None else ray_directions
        C, K = num_classes, len(self.thresholds)
        self.add_state("gt_count", torch.zeros(C, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("pred_count", torch.zeros(C, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("tp_count", torch.zeros(K, C, dtype=torch.long), dist_reduce_fx="sum")
        # samples cast from the default single origin / from origins given to update
        self.add_state("one_origin_samples", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("given_origin_samples", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred: Tensor, target: Tensor, origins=None) -> None:
        """pred: (B, X, Y, Z) integer labels in [0, num_classes); target: the same, or 255 = unknown
        (rays that first meet a 255 voxel are not evaluated; see the module docstring).

        origins: None (``origin`` for every sample), a (T, 3) tensor for every sample, a (B, T, 3)
        tensor, or a list of B (T_b, 3) tensors; metres in the ego frame of the grid.
        """
        check_label_grids(pred, target, None, "RayIoU")
        if pred.dim() == 3:
            pred, target = pred[None], target[None]
        if pred.numel() and (pred.min() < 0 or pred.max() >= self.num_classes):
            raise ValueError(f"RayIoU: pred labels must be in [0, {self.num_classes})")
        known = target[target != IGNORE_INDEX]
        if known.numel() and (known.min() < 0 or known.max() >= self.num_classes):
            raise ValueError(f"RayIoU: target labels must be in [0, {self.num_classes}) or {IGNORE_INDEX} (unknown)")
        B = pred.shape[0]
        if origins is None:
            per_sample = [self.default_origins] * B
            self.one_origin_samples += B
        elif isinstance(origins, Tensor) and origins.dim() == 2:
            per_sample = [origins] * B
        else:
            per_sample = list(origins)
            if len(per_sample) != B:
                raise ValueError(f"RayIoU: {len(per_sample)} origin sets for a batch of {B}")
        if origins is not None:
            self.given_origin_samples += B
        C = self.num_classes
        thr = torch.tensor(self.thresholds, dtype=torch.float64)
        for b in range(B):
            o, d = rays_in_voxel_units(per_sample[b].reshape(-1, 3), self.directions, self.range_min, self.voxel_size)
            gt_cls, gt_depth = ray_classes_and_depths(target[b].cpu(), o, d, self.free_id, self.voxel_size)
            pr_cls, pr_depth = ray_classes_and_depths(pred[b].cpu(), o, d, self.free_id, self.voxel_size)
            valid = (gt_cls != self.free_id) & (gt_cls != IGNORE_INDEX)  # free or unknown: not evaluated
            gt_cls, gt_depth, pr_cls, pr_depth = gt_cls[valid], gt_depth[valid], pr_cls[valid], pr_depth[valid]
            same = gt_cls == pr_cls
            close = (pr_depth - gt_depth).abs()[None] < thr[:, None]  # (K, N)
            tp = torch.stack([torch.bincount(gt_cls[same & c], minlength=C) for c in close])
            dev = self.gt_count.device
            self.gt_count += torch.bincount(gt_cls, minlength=C).to(dev)
            self.pred_count += torch.bincount(pr_cls, minlength=C).to(dev)
            self.tp_count += tp.to(dev)

    def origins_used(self) -> str:
        """``"one_origin"`` (every sample cast from ``origin`` only), ``"given"`` (every sample from the
        origins passed to ``update``), ``"mixed"``, or ``"none"`` before any sample."""
        one, given = int(self.one_origin_samples), int(self.given_origin_samples)
        names = {(False, False): "none", (True, False): "one_origin", (False, True): "given"}
        return names.get((one > 0, given > 0), "mixed")

    def compute(self) -> dict[str, Tensor]:
        iou = iou_from_counts(self.tp_count, self.gt_count[None], self.pred_count[None])
        keep = [c for c in range(self.num_classes) if c != self.free_id]
        per_class = iou[:, keep]
        return {
            "rayiou": per_class.nanmean(),
            "rayiou_at": per_class.nanmean(dim=1),
            "per_class": per_class,
            "gt_count": self.gt_count.clone(),
            "pred_count": self.pred_count.clone(),
            "tp_count": self.tp_count.clone(),
        }
