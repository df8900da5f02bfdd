"""The two settings of the untrained density, ``renderer.initial_density`` and ``renderer.density_shift``,
and the depth head's ``inside_grid_only`` under ``free_rays``: combinations that would silently stack or do
nothing are refused at load, naming the keys."""

import pytest

from h3o.config.load import ConfigError, load_config
from h3o.model.renderer import RendererConfig


def test_initial_density_and_density_shift_do_not_stack():
    """Under density_from=features both move the start: softplus(softplus^-1(0.3) - 5) is 0.002 /m, neither
    setting's value. Each alone is accepted; both non-zero are refused naming both keys."""
    RendererConfig(initial_density=0.3).check()
    RendererConfig(density_shift=-5.0).check()
    with pytest.raises(ValueError, match=r"density_shift.*initial_density|initial_density.*density_shift"):
        RendererConfig(initial_density=0.3, density_shift=-5.0).check()
    with pytest.raises(ConfigError, match=r"model\.renderer.*density_shift.*initial_density"):
        load_config(["conf/occ3d_nuscenes.yaml"], ["model.renderer.density_shift=-5.0"])
    cfg = load_config(["conf/occ3d_nuscenes.yaml"], ["model.renderer.density_shift=-5.0", "model.renderer.initial_density=0"])
    assert cfg.model.renderer.density_shift == -5.0


def test_inside_grid_only_acts_without_free_rays_and_is_refused_off_under_them():
    """Without free_rays the key decides whether a LiDAR point beyond where its ray leaves the grid (45 m
    against t_far 30 m) is a depth target; under free_rays such a point is always a free-space ray, so
    ``inside_grid_only: false`` would change nothing and is refused naming both keys."""
    import torch

    from h3o.model.heads.depth import DepthHeadConfig

    rendered = torch.tensor([[5.0, 30.0], [5.0, 30.0]])
    target = torch.tensor([12.0, 45.0])
    for inside, want in ((True, [True, False]), (False, [True, True])):
        cfg = DepthHeadConfig(free_rays=False, inside_grid_only=inside)
        cfg.check()
        surf, free = cfg.build(4, 5)._split(rendered, target, None)
        assert surf.tolist() == want and not free.any()
    DepthHeadConfig(free_rays=True, inside_grid_only=True).check()
    with pytest.raises(ValueError, match=r"inside_grid_only.*free_rays"):
        DepthHeadConfig(free_rays=True, inside_grid_only=False).check()
    with pytest.raises(ConfigError, match=r"model\.aux\.depth.*inside_grid_only.*free_rays"):
        load_config(["conf/synthetic.yaml"], ["model.aux.depth.inside_grid_only=false"])
    load_config(["conf/synthetic.yaml"], ["model.aux.depth.inside_grid_only=false", "model.aux.depth.free_rays=false"])
