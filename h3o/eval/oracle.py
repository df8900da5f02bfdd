"""The ceiling of the 2D labels: a free per-voxel logit volume (no network) fitted to one scene's 2D labels
through the training renderer and its losses, then scored against the scene's 3D labels inside mask_camera.

The volume plays both the occupancy logits and the features (``density_from: occupancy``, semantics from
the occupancy logits, the normal MLP reading the logits), so every rendered head of the config acts on it.
What it reaches is what the labels (and the renderer's rules: which pixels, free space, the ray count) can
tell about the scene; the gap between it and a trained 2D-only model is the learner's, and the gap between
it and 100 is the labels'. Used by ``python -m h3o.oracle``.

``place_labels`` builds the volume straight from the labels instead (``python -m h3o.oracle --placement``):
each voxel that holds back-projected LiDAR label points takes their most frequent class, every other voxel
is free. No renderer and no fit: what it scores is what the labelled points themselves say about the
scene's voxels, the bound a volume that matches them voxel for voxel reaches.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from h3o.core.geometry import grid_shape
from h3o.data.contract import collate
from h3o.metrics.occ3d import Occ3DMIoU, geometry_scores, pooled_miou
from h3o.model.density import start_nearly_empty
from h3o.model.net import ModelConfig, build_renderer
from h3o.model.raymarch import majority_classes
from h3o.model.rays import label_points
from h3o.model.renderer import append_neighbour_views


@dataclass
class OracleResult:
    token: str
    miou: float
    """mIoU (percent) of the fitted volume's argmax inside mask_camera."""
    first_loss: float
    last_loss: float
    rays_per_step: float
    """Rays rendered per step (mean): what the ray budget let through."""
    neighbour_rays_per_step: float = 0.0
    """Of those, rays of neighbouring poses (the sample's ``nb_*`` labels, ``data.neighbour_views``)."""
    confusion: list | None = None
    """(K, K) confusion matrix inside mask_camera, rows true, columns predicted (``Occ3DMIoU``): the scenes'
    matrices summed give the pooled mIoU and geometry (``h3o.metrics.occ3d.pooled_miou``, ``geometry_scores``)."""
    geo_iou: float = float("nan")
    """Occupied-versus-free IoU inside mask_camera (percent; ``geometry_scores``)."""
    geo_precision: float = float("nan")
    geo_recall: float = float("nan")
    class_acc_hits: float = float("nan")
    """Share of the geometric hits (true and predicted occupied) given their true class (percent)."""
    counts: dict | None = None
    """What reached each loss, summed over the fit's steps (the renderer's ``rays/*`` counts)."""


def oracle_model_config(model: ModelConfig) -> ModelConfig:
    """``model`` with the renderer reading a free logit volume: density and semantics from the logits,
    the heads' features the logits themselves (``occ_head.channels`` = the number of classes)."""
    m = copy.deepcopy(model)
    m.renderer.density_from = "occupancy"
    m.renderer.density_shift = 0.0
    m.occ_head.channels = m.num_classes
    for name in ("semantics", "semantics_dense"):
        head = getattr(m.aux, name, None)
        if head is not None:
            head.from_occupancy = True
    return m


def fit_oracle(sample: dict, model: ModelConfig, free_id: int, steps: int = 300, lr: float = 0.1, seed: int = 0,
               initial_density: float = 0.01) -> tuple[torch.Tensor, OracleResult]:
    """Fit a (1, K, X, Y, Z) logit volume to one sample's 2D labels (``sample``: one raw sample of the
    prepared dataset, with its 2D label maps, its neighbouring poses' where it was read with
    ``neighbours``, and its 3D labels); returns the volume and its scores. The volume starts at
    ``initial_density`` per metre: the oracle's own start (the one docs/results/oracle was fitted from),
    not ``model.renderer.initial_density``, which starts a network."""
    torch.manual_seed(seed)
    m = oracle_model_config(model)
    renderer = build_renderer(m, None, free_id)
    if renderer is None:
        raise ValueError("oracle: the config enables no rendered head (model.aux)")
    renderer.train()
    g = m.grid
    shape = [round((hi - lo) / g.voxel_size) for lo, hi in zip(g.range_min, g.range_max)]
    bias = torch.zeros(m.num_classes)
    start_nearly_empty(None, bias, initial_density, g.voxel_size, free_id)
    volume = (bias.view(1, -1, 1, 1, 1) + 0.01 * torch.randn(1, m.num_classes, *shape)).requires_grad_(True)
    batch = collate([sample])
    params = [volume] + list(renderer.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    weights = renderer.loss_weights()
    losses_seen, rays, nb_rays, counts = [], [], [], {}
    for _ in range(steps):
        losses, info = renderer(volume, batch, logits=volume)
        total = sum(weights[k] * v for k, v in losses.items())
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        losses_seen.append(float(total.detach()))
        rays.append(info["num_rays"])
        nb_rays.append(info.get("rays/neighbour", 0))
        for k, v in info.items():
            if k.startswith("rays/") or k == "num_rays":
                counts[k] = counts.get(k, 0) + int(v)
    n = max(1, len(rays))
    return volume.detach(), scored(str(sample.get("token", "")), volume.detach().argmax(1), batch, m.num_classes, free_id,
                                   losses_seen[0], losses_seen[-1], sum(rays) / n, sum(nb_rays) / n, counts)


def scored(token: str, pred: torch.Tensor, batch: dict, num_classes: int, free_id: int, first_loss: float, last_loss: float,
           rays: float, nb_rays: float, counts: dict | None = None) -> OracleResult:
    """An ``OracleResult`` of the (1, X, Y, Z) int64 volume ``pred`` against the batch's ``occ`` inside its
    ``mask_camera``: its mIoU, confusion matrix and geometry scores."""
    metric = Occ3DMIoU(num_classes, free_id)
    metric.update(pred, batch["occ"], batch["mask_camera"])
    out = metric.compute()
    return OracleResult(token, float(out["miou"]) * 100.0, first_loss, last_loss, rays, nb_rays,
                        out["confusion"].tolist(), **geometry_scores(out["confusion"], free_id), counts=counts)


def placeable_pixels(depth: torch.Tensor, semantics: torch.Tensor, num_classes: int, free_id: int,
                     ignore_id: int = 255) -> torch.Tensor:
    """(N, h, w) bool: the label pixels ``place_labels`` back-projects, those with a depth (> 0) and a
    class of the grid other than free (``ignore_id`` and out-of-range ids are not)."""
    c = semantics.long()
    return (depth > 0) & (c != ignore_id) & (c >= 0) & (c < num_classes) & (c != free_id)


def place_labels(cam2ego: torch.Tensor, intrinsics: torch.Tensor, depth: torch.Tensor, semantics: torch.Tensor, range_min,
                 range_max, voxel_size: float, num_classes: int, free_id: int, ignore_id: int = 255) -> torch.Tensor:
    """(X, Y, Z) int64 labels placed where the LiDAR 2D labels of one sample lie.

    Every ``placeable_pixels`` pixel (a depth and a class other than free) is back-projected from its pixel centre
    (``pixel_rays``); a voxel holding such points takes their most frequent class (the lowest id on a tie),
    every other voxel ``free_id``. Points outside the grid are dropped.

    Args:
        cam2ego: (N, 4, 4); intrinsics: (N, 3, 3) of the label maps; depth: (N, h, w) camera-z metres (0 =
            none); semantics: (N, h, w) class ids. Neighbour views are more cameras (their poses in
            the current ego frame).
    """
    shape = grid_shape(range_min, range_max, voxel_size)
    on = placeable_pixels(depth, semantics, num_classes, free_id, ignore_id).reshape(-1)
    pts = label_points(cam2ego.double(), intrinsics.double(), depth, on)
    labels = majority_classes(pts, semantics.reshape(-1).long()[on], num_classes, range_min, voxel_size, shape)
    return labels.masked_fill(labels < 0, free_id).view(*shape)


def placement_ceiling(sample: dict, model: ModelConfig, free_id: int) -> OracleResult:
    """``place_labels`` of one raw sample (its current cameras, and its neighbouring poses' where it was
    read with ``neighbours``), scored like ``fit_oracle``'s volume inside mask_camera; the loss fields
    are 0 (nothing is fitted), the ray counts the pixels placed (``placeable_pixels``: of the current
    cameras, and of the neighbouring poses)."""
    g = model.grid
    batch = collate([sample])
    n_cur = int(batch["cam2ego"].shape[1])
    views = append_neighbour_views(batch, ["depth", "semantics"]) if "nb_cam2ego" in batch else batch
    cams, K, depth, sem = (views[k][0] for k in ("cam2ego", "label_intrinsics", "depth", "semantics"))
    labels = place_labels(cams, K, depth, sem, g.range_min, g.range_max, g.voxel_size, model.num_classes, free_id)
    placed = placeable_pixels(depth, sem, model.num_classes, free_id).flatten(1).sum(1).double()
    return scored(str(sample.get("token", "")), labels[None], batch, model.num_classes, free_id, 0.0, 0.0,
                  float(placed.sum()), float(placed[n_cur:].sum()))


def pooled_summary(results: list[OracleResult], free_id: int) -> dict[str, float]:
    """The pooled scores of scene results that carry a confusion matrix (one matrix summed over the scenes):
    {'miou', 'geo_iou', 'geo_precision', 'geo_recall', 'class_acc_hits', 'scenes'}; {} when none does."""
    mats = [torch.as_tensor(r.confusion, dtype=torch.long) for r in results if r.confusion is not None]
    if not mats:
        return {}
    total = torch.stack(mats).sum(0)
    return {"miou": pooled_miou([total], free_id), **geometry_scores(total, free_id), "scenes": len(mats)}
