"""The ceiling of the 2D labels: a free per-voxel logit volume (no network) fitted to one scene's 2D labels
through the training renderer and its losses, then scored against the scene's 3D labels inside mask_camera.

The volume plays both the occupancy logits and the features (``density_from: occupancy``, semantics from
the occupancy logits, the normal MLP reading the logits), so every rendered head of the config acts on it.
What it reaches is what the labels (and the renderer's rules: which pixels, free space, the ray count) can
tell about the scene; the gap between it and a trained 2D-only model is the learner's, and the gap between
it and 100 is the labels'. Used by ``python -m h3o.oracle``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from h3o.data.contract import collate
from h3o.metrics.suite import OccupancySuite
from h3o.model.density import start_nearly_empty
from h3o.model.net import ModelConfig, build_renderer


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
    losses_seen, rays, nb_rays = [], [], []
    for _ in range(steps):
        losses, info = renderer(volume, batch, logits=volume)
        total = sum(weights[k] * v for k, v in losses.items())
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        losses_seen.append(float(total.detach()))
        rays.append(info["num_rays"])
        nb_rays.append(info.get("rays/neighbour", 0))
    with torch.no_grad():
        suite = OccupancySuite(m.num_classes, free_id, g.voxel_size, g.range_min, full=False)
        suite.update(volume.argmax(1), batch["occ"], batch["mask_camera"])
        miou = float(suite.miou.compute()["miou"]) * 100.0
    n = max(1, len(rays))
    return volume.detach(), OracleResult(str(sample.get("token", "")), miou, losses_seen[0], losses_seen[-1], sum(rays) / n,
                                         sum(nb_rays) / n)
