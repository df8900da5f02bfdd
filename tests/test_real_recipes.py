"""The real-data configs' 2D-only recipe: the start and the free-space rays of the synthetic one."""

import math

import pytest
import torch

from h3o.config.load import load_config
from h3o.config.schema import to_object
from h3o.lit.module import H3OModule, OptimConfig
from h3o.model.density import occupancy_density, softplus_density

FOG = math.log(2.0)
"""Density (per metre) of an untrained 'features' volume at PyTorch's initialisation: softplus(0) = ln 2."""


@pytest.mark.parametrize(("base", "free_id"), [("conf/occ3d_nuscenes.yaml", 17), ("conf/semantickitti.yaml", 0),
                                               ("conf/synthetic.yaml", 17)])
def test_the_2d_only_recipe_starts_out_of_the_fog_with_free_rays(base, free_id):
    """The untrained model of each base config under conf/experiments/2d_only.yaml renders, where its features
    are zero, the density of the synthetic recipe's start (0.3 /m: a 25 m ray keeps exp(-7.5) of its light
    rather than exp(-17) in the ln 2 /m fog), and its depth head turns rays that meet no surface inside the
    grid (LiDAR points beyond it) into free-space rays."""
    cfg = to_object(load_config([base, "conf/experiments/2d_only.yaml"], ["model.backbone.name=resnet18"]))
    assert cfg.data.occ_label_fraction == 0.0 and cfg.model.aux.depth.free_rays
    m = H3OModule(cfg.model, OptimConfig(), free_id=free_id, class_names=[str(i) for i in range(cfg.model.num_classes)])
    C = cfg.model.occ_head.channels
    if cfg.model.renderer.density_from == "features":
        tau = softplus_density(m.renderer.density_head(torch.zeros(1, C, 1, 1, 1)), cfg.model.renderer.density_shift)
    else:
        logits = m.net.occ_head.classifier(torch.zeros(1, m.net.occ_head.classifier.in_channels, 1, 1, 1))
        tau = occupancy_density(logits, free_id, cfg.model.grid.voxel_size, m.class_weights)
    assert float(tau) == pytest.approx(0.3, rel=1e-4) and float(tau) < FOG / 2
    # a LiDAR point beyond where its ray leaves the grid is a free ray; 0 (no return) is no label
    depth = m.renderer.heads["depth"]
    rendered = torch.tensor([[5.0, 30.0], [5.0, 30.0], [5.0, 30.0]])
    surf, free = depth._split(rendered, torch.tensor([12.0, 45.0, 0.0]), None)
    assert surf.tolist() == [True, False, False] and free.tolist() == [False, True, False]
