"""The training objective: the weighted sum of the 3D occupancy terms and the rendered heads' terms."""

from __future__ import annotations

import torch

from h3o.data.classes import IGNORE_INDEX
from h3o.model.losses import lovasz_softmax, occupancy_ce
from h3o.model.net import H3ONet, ModelConfig


def occupancy_terms(logits: torch.Tensor, batch: dict, model_cfg: ModelConfig, class_weights: torch.Tensor | None
                    ) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
    """The 3D loss terms of logits (B, K, X, Y, Z) against ``batch["occ"]`` and their weights:
    {"occ": cross-entropy [, "lovasz": Lovasz-softmax if ``model.lovasz_weight`` > 0]}, over the voxels
    of ``model.occ_mask``."""
    mask = {"camera": batch.get("mask_camera"), "lidar": batch.get("mask_lidar"), "none": None}[model_cfg.occ_mask]
    terms = {"occ": occupancy_ce(logits, batch["occ"], mask, class_weights)}
    weights = {"occ": 1.0}
    if model_cfg.lovasz_weight > 0:
        terms["lovasz"] = lovasz_softmax(logits, batch["occ"], mask)
        weights["lovasz"] = float(model_cfg.lovasz_weight)
    return terms, weights


def occupancy_voxels(batch: dict, model_cfg: ModelConfig) -> torch.Tensor:
    """The number of voxels of a batch that the 3D loss counts: labelled (not 255) inside ``model.occ_mask``."""
    mask = {"camera": batch.get("mask_camera"), "lidar": batch.get("mask_lidar"), "none": None}[model_cfg.occ_mask]
    labelled = batch["occ"] != IGNORE_INDEX
    return (labelled if mask is None else labelled & mask.bool()).sum()


def loss_terms(net: H3ONet, renderer, batch: dict, model_cfg: ModelConfig, class_weights: torch.Tensor | None,
               render: bool = True, counts: dict | None = None) -> dict[str, torch.Tensor]:
    """Unweighted loss terms and the weighted total of one batch: {"occ": ..., head: ..., "total": ...};
    the renderer's heads (``renderer`` None: none) only with ``render``. ``counts``, when given, receives
    what reached each loss: ``occ_voxels`` (3D-labelled voxels counted) and the renderer's ray counts."""
    feats, logits = net.features(batch["images"], batch["intrinsics"], batch["cam2ego"])
    terms, weights3d = occupancy_terms(logits, batch, model_cfg, class_weights)
    if counts is not None:
        counts["occ_voxels"] = int(occupancy_voxels(batch, model_cfg))
    total = sum(weights3d[k] * v for k, v in terms.items())
    if render and renderer is not None:
        aux, info = renderer(feats, batch, class_weights=class_weights, logits=logits)
        if counts is not None:
            counts.update(info)
        weights = renderer.loss_weights()
        for name, value in aux.items():
            terms[name] = value
            total = total + weights[name] * value
    terms["total"] = total
    return terms
