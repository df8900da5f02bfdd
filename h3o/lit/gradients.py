"""How much each loss term pulls on the occupancy features: each weighted term's gradient on the
occupancy-head features (norm, share of the sum of norms, cosine with the 3D loss's gradient, share of
voxels reached). The rendered terms reach the 3D output only through these features, so this is where
2D supervision competes with the 3D loss (``python -m h3o.diagnostics``)."""

from __future__ import annotations

import torch
from torch import Tensor


def loss_terms_from_features(module, batch: dict, rays_per_sample: int | None = None) -> tuple[Tensor, dict[str, Tensor], dict[str, float]]:
    """The occupancy features (B, C, X, Y, Z) and every unweighted loss term computed from them,
    as ``H3OModule.compute_losses`` does, and the terms' weights ({"occ": 1, head: lambda, ...})."""
    feats, logits = module.net.features(batch["images"], batch["intrinsics"], batch["cam2ego"])
    terms, weights = module.occupancy_terms(logits, batch)
    if module.renderer is not None:
        aux, _ = module.renderer(feats, batch, rays_per_sample, class_weights=module.class_weights, logits=logits)
        terms.update(aux)
        weights.update(module.renderer.loss_weights())
    return feats, terms, weights


def term_gradients(module, batch: dict, rays_per_sample: int | None = None):
    """({term: d(weight * loss)/d features (B, C, X, Y, Z)}, {term: loss}, {term: weight}) from one
    forward pass; the gradients sum to that of the training loss's total."""
    feats, terms, weights = loss_terms_from_features(module, batch, rays_per_sample)
    grads = {}
    names = list(terms)
    for i, name in enumerate(names):
        w = float(weights[name])
        g = torch.autograd.grad(w * terms[name], feats, retain_graph=i < len(names) - 1, allow_unused=True)[0]
        grads[name] = torch.zeros_like(feats) if g is None else g.detach()
    return grads, terms, weights


def feature_gradient_shares(module, batch: dict, rays_per_sample: int | None = None) -> dict[str, dict[str, float]]:
    """Per loss term: ``weight``, ``loss`` (unweighted), ``grad_norm`` (L2 norm of the gradient of
    ``weight * loss`` with respect to the occupancy features), ``share`` (grad_norm over the sum of
    all terms' grad_norm), ``cos_occ`` (cosine between its gradient and the 3D loss's) and
    ``voxels_reached`` (share of feature voxels with a non-zero gradient from it).

    Runs one forward pass in the module's current mode (train: jittered, ray-subsampled as in
    training); the parameters' ``.grad`` are left untouched.
    """
    grads, terms, weights = term_gradients(module, batch, rays_per_sample)
    total = sum(float(g.norm()) for g in grads.values())
    g_occ = grads["occ"].flatten().double()
    out = {}
    for name, g in grads.items():
        gn = float(g.norm())
        gf = g.flatten().double()
        denom = float(gf.norm() * g_occ.norm())
        reached = g.abs().amax(dim=1) > 0  # (B, X, Y, Z): any channel receives gradient
        out[name] = {
            "weight": float(weights[name]),
            "loss": float(terms[name].detach()),
            "grad_norm": gn,
            "share": gn / total if total > 0 else float("nan"),
            "cos_occ": float((gf @ g_occ) / denom) if denom > 0 else float("nan"),
            "voxels_reached": float(reached.float().mean()),
        }
    return out


def average_shares(per_batch: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """Mean of each number over batches (NaN entries skipped)."""
    out = {}
    for name in per_batch[0]:
        out[name] = {}
        for key in per_batch[0][name]:
            vals = [b[name][key] for b in per_batch if b[name][key] == b[name][key]]
            out[name][key] = sum(vals) / len(vals) if vals else float("nan")
    return out
